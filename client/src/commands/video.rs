//! Videos the server records (`ciql eval --video`, `ciql datasets show --video`): chunks in,
//! one MP4 file per video out, each written whole into a temporary file beside it and
//! renamed into place when its last chunk (with the summary) has arrived, so a broken
//! stream leaves no partial video under a final name.
use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use ciql_proto::v1 as pb;
use serde_json::{Value, json};

/// A video file name the server may ask for: lowercase letters, digits and dashes, then
/// `.mp4` (never a path: a hostile server must not write outside the folder).
fn safe_name(name: &str) -> anyhow::Result<&str> {
    let stem = name.strip_suffix(".mp4").unwrap_or("");
    if stem.is_empty()
        || stem.len() > 64
        || !stem.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
    {
        anyhow::bail!("the server named a video {name:?}, which is not a plain .mp4 file name");
    }
    Ok(name)
}

/// Writes every video of `stream` into `dir`; says so per video (on stderr under `--json`,
/// whose stdout is the one JSON document) and returns each video's summary.
pub async fn save(
    mut stream: tonic::Streaming<pb::VideoChunk>,
    dir: &Path,
    json_out: bool,
) -> anyhow::Result<Vec<Value>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut open: Option<(u32, String, tempfile::NamedTempFile)> = None;
    let mut saved = Vec::new();
    while let Some(chunk) = stream.message().await? {
        let name = safe_name(&chunk.name)?.to_owned();
        if open.as_ref().is_some_and(|(index, _, _)| *index != chunk.index) {
            anyhow::bail!("the server started video {} before ending the last", chunk.index);
        }
        if open.is_none() {
            let file = tempfile::NamedTempFile::new_in(dir)
                .with_context(|| format!("creating a file in {}", dir.display()))?;
            // A file for the user to open: the usual mode, not the temporary's 0600.
            use std::os::unix::fs::PermissionsExt as _;
            std::fs::set_permissions(file.path(), std::fs::Permissions::from_mode(0o644))?;
            open = Some((chunk.index, name.clone(), file));
        }
        let (_, _, file) = open.as_mut().expect("opened above");
        file.write_all(&chunk.data).context("writing a video")?;
        let Some(summary) = chunk.summary else { continue };
        let (_, name, file) = open.take().expect("opened above");
        file.as_file().sync_all().context("writing a video")?;
        let path: PathBuf = dir.join(&name);
        file.persist(&path).with_context(|| format!("writing {}", path.display()))?;
        let line = describe(&path, &summary);
        if json_out {
            eprintln!("{line}")
        } else {
            println!("{line}")
        }
        saved.push(json!({
            "path": path, "frames": summary.frames, "width": summary.width,
            "height": summary.height, "fps": summary.fps, "bytes": summary.bytes,
            "seed": summary.seed, "grasped": summary.grasped, "lifted": summary.lifted,
            "mean_confidence": summary.mean_confidence,
        }));
    }
    if let Some((index, name, _)) = open {
        anyhow::bail!("the stream ended inside video {index} ({name}); it was not kept");
    }
    Ok(saved)
}

fn describe(path: &Path, s: &pb::VideoSummary) -> String {
    let what = match s.mean_confidence {
        Some(w) => format!("mean confidence {w:.2}"),
        None => format!(
            "seed {}, grasp {}, lift {}",
            s.seed,
            if s.grasped { "yes" } else { "no" },
            if s.lifted { "yes" } else { "no" }
        ),
    };
    format!(
        "wrote {} ({} frames of {}x{} at {} fps, {what})",
        path.display(),
        s.frames,
        s.width,
        s.height,
        s.fps
    )
}

/// `--camera` values as the request carries them.
pub fn options(cameras: &[String]) -> Option<pb::VideoOptions> {
    Some(pb::VideoOptions { cameras: cameras.to_vec() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_mp4_names_are_written() {
        assert!(safe_name("episode-000.mp4").is_ok());
        assert!(safe_name("trajectory-12.mp4").is_ok());
        for bad in ["../x.mp4", "/etc/passwd", "a/b.mp4", ".mp4", "x.MP4", "x.mp4.sh", "Évian.mp4"]
        {
            assert!(safe_name(bad).is_err(), "{bad}");
        }
    }
}
