//! Scenes: compiled MuJoCo models of the IIWA workcell. A dataset recorded in robosuite
//! carries its scene as MJCF (`model_file`), with mesh and texture paths into the recording
//! machine's robosuite install; [`load_recorded`] points them at the robosuite 1.5.2 assets
//! that `make deps` installs, so the data replay in the exact scene they were recorded in.
use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;

use crate::error::{Error, Result};

/// Where robosuite's model assets sit inside any robosuite install.
const ROBOSUITE_ASSETS_MARKER: &str = "robosuite/models/assets/";

/// The robosuite assets folder: `CIQL_ASSETS` at run time, else the checkout's
/// `.deps/robosuite/assets` this binary was built in.
pub fn assets_dir() -> PathBuf {
    std::env::var_os("CIQL_ASSETS")
        .map(PathBuf::from)
        .or_else(|| option_env!("CIQL_ASSETS").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(".deps/robosuite/assets"))
}

/// Rewrites every `file="..."` of a recorded robosuite MJCF to the installed assets.
/// robosuite 1.5 renamed the `mounts` folder to `bases`.
pub fn remap_asset_paths(xml: &str, assets: &Path) -> Result<String> {
    let mut out = String::with_capacity(xml.len() + 4096);
    let mut rest = xml;
    while let Some(start) = rest.find("file=\"") {
        let value_start = start + "file=\"".len();
        let value_len = rest[value_start..]
            .find('"')
            .ok_or_else(|| Error::invalid("model_file", "unterminated file attribute"))?;
        let original = &rest[value_start..value_start + value_len];
        let relative = original
            .find(ROBOSUITE_ASSETS_MARKER)
            .map(|i| &original[i + ROBOSUITE_ASSETS_MARKER.len()..])
            .ok_or_else(|| Error::invalid("model_file", format!("asset {original:?} is not inside a robosuite install")))?;
        let relative = match relative.strip_prefix("mounts/") {
            Some(tail) => format!("bases/{tail}"),
            None => relative.to_owned(),
        };
        let path = assets.join(&relative);
        if !path.exists() {
            return Err(Error::FailedPrecondition(format!(
                "asset {relative} of the recorded scene is missing from {} (run `make deps`)",
                assets.display()
            )));
        }
        out.push_str(&rest[..value_start]);
        out.push_str(&path.to_string_lossy());
        rest = &rest[value_start + value_len..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Compiles a recorded robosuite scene against the installed assets.
pub fn load_recorded(model_xml: &str, assets: &Path) -> Result<MjModel> {
    let xml = remap_asset_paths(model_xml, assets)?;
    MjModel::from_xml_string(&xml)
        .map_err(|e| Error::FailedPrecondition(format!("the recorded scene does not compile in MuJoCo {}: {e}", mujoco_rs::mujoco_version())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recorded_paths_point_into_the_installed_assets_and_mounts_become_bases() {
        let assets = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(assets.path().join("bases/meshes")).unwrap();
        std::fs::create_dir_all(assets.path().join("textures")).unwrap();
        std::fs::write(assets.path().join("bases/meshes/pedestal.stl"), b"").unwrap();
        std::fs::write(assets.path().join("textures/wood.png"), b"").unwrap();
        let xml = r#"<mesh file="/home/x/robosuite/models/assets/mounts/meshes/pedestal.stl"/><texture file="/opt/robosuite/models/assets/textures/wood.png"/>"#;
        let out = remap_asset_paths(xml, assets.path()).unwrap();
        let base = assets.path().display();
        assert_eq!(out, format!(r#"<mesh file="{base}/bases/meshes/pedestal.stl"/><texture file="{base}/textures/wood.png"/>"#));
    }

    #[test]
    fn a_missing_asset_is_named() {
        let assets = tempfile::tempdir().unwrap();
        let xml = r#"<mesh file="/x/robosuite/models/assets/robots/iiwa/meshes/link_9.stl"/>"#;
        let err = remap_asset_paths(xml, assets.path()).unwrap_err();
        assert!(err.to_string().contains("robots/iiwa/meshes/link_9.stl"), "{err}");
    }
}
