//! Checkpoints: the actor, critic and target weights as safetensors, beside a JSON manifest
//! of the learner's configuration, the env spec and the run's progress. A checkpoint loads
//! back into a learner that acts bit-identically.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::Device;

use super::learner::{Learner, LearnerConfig};
use crate::error::{Error, Result};
use crate::sim::registry::EnvSpec;

/// The JSON beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub learner: LearnerConfig,
    pub env: EnvSpec,
    /// The confidence prior the learner was built with.
    pub mean_confidence: f64,
    /// Updates done when saved.
    pub updates: usize,
    /// Grasp success rate: the re-test's (`tested`) where it was re-tested.
    pub success_rate: Option<f64>,
    /// The re-test on held-out episodes, pooled over its test seeds (absent from checkpoints
    /// saved before the protocol re-tested them, and from those not re-tested).
    #[serde(default)]
    pub tested: Option<crate::learn::evaluate::Evaluation>,
}

/// A checkpoint as written: its folder, its manifest and its files' digest (what a policy
/// records when it registers the checkpoint, and checks whenever it loads it).
#[derive(Debug, Clone, PartialEq)]
pub struct Saved {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// sha256 (hex) of [`digest`].
    pub sha256: String,
    pub bytes: u64,
}

impl Saved {
    /// The checkpoint in `dir`, described from its files (one this process did not write).
    pub fn read(dir: &Path) -> Result<Self> {
        Self::written(dir, read_manifest(dir)?)
    }

    fn written(dir: &Path, manifest: Manifest) -> Result<Self> {
        let (sha256, bytes) = digest(dir)?;
        Ok(Self { dir: dir.to_owned(), manifest, sha256, bytes })
    }
}

const MANIFEST: &str = "manifest.json";
const ACTOR: &str = "actor.safetensors";
const CRITIC: &str = "critic.safetensors";
const TARGET: &str = "target.safetensors";
/// The actor's Polyak average (with `actor_polyak`) and the observation normalisation (with
/// `obs_norm`): written only by learners that have them.
const AVERAGE: &str = "actor_average.safetensors";
const OBS_NORM: &str = "obs_norm.safetensors";
const OPTIONAL: [&str; 2] = [AVERAGE, OBS_NORM];

fn io(e: impl std::fmt::Display, path: &Path) -> Error {
    Error::native(format_args!("checkpoint {}", path.display()), e)
}

/// Writes the folder `dir` atomically: `fill` writes its files into `dir.partial`, which is
/// then renamed over `dir`. A write that fails (a full disk) removes the partial folder and
/// leaves `dir` as it was. `what` names the folder in errors.
pub(crate) fn write_folder(
    dir: &Path,
    what: &str,
    fill: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    let partial = dir.with_extension("partial");
    let _ = std::fs::remove_dir_all(&partial);
    let written = (|| {
        std::fs::create_dir_all(&partial)
            .map_err(|e| Error::io(format_args!("{what} {}", partial.display()), e))?;
        fill(&partial)?;
        let _ = std::fs::remove_dir_all(dir);
        std::fs::rename(&partial, dir)
            .map_err(|e| Error::io(format_args!("{what} {}", dir.display()), e))
    })();
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&partial);
    }
    written
}

fn write_manifest(manifest: &Manifest, dir: &Path) -> Result<()> {
    let json = serde_json::to_vec_pretty(manifest).map_err(|e| io(e, dir))?;
    std::fs::write(dir.join(MANIFEST), json)
        .map_err(|e| Error::io(format_args!("checkpoint {}", dir.display()), e))
}

/// Writes the checkpoint `dir` atomically ([`write_folder`]).
pub fn save(learner: &Learner, manifest: &Manifest, dir: &Path) -> Result<Saved> {
    write_folder(dir, "checkpoint", |partial| {
        for (params, name) in [
            (&learner.actor_params, ACTOR),
            (&learner.critic_params, CRITIC),
            (&learner.target_params, TARGET),
        ] {
            tch::Tensor::write_safetensors(&params.named(), partial.join(name))
                .map_err(|e| io(e, partial))?;
        }
        if let Some(average) = &learner.average_params {
            tch::Tensor::write_safetensors(&average.named(), partial.join(AVERAGE))
                .map_err(|e| io(e, partial))?;
        }
        if let Some(norm) = &learner.obs_norm {
            tch::Tensor::write_safetensors(&norm.named(), partial.join(OBS_NORM))
                .map_err(|e| io(e, partial))?;
        }
        write_manifest(manifest, partial)
    })?;
    Saved::written(dir, manifest.clone())
}

fn read_manifest(dir: &Path) -> Result<Manifest> {
    serde_json::from_slice(&std::fs::read(dir.join(MANIFEST)).map_err(|e| io(e, dir))?)
        .map_err(|e| io(e, dir))
}

/// Changes the manifest of the checkpoint in `dir` by `edit`, in place: written beside it,
/// then renamed over it (the weights are not touched).
pub fn annotate(dir: &Path, edit: impl FnOnce(&mut Manifest)) -> Result<Saved> {
    let mut manifest = read_manifest(dir)?;
    edit(&mut manifest);
    let json = serde_json::to_vec_pretty(&manifest).map_err(|e| io(e, dir))?;
    let partial = dir.join("manifest.json.partial");
    let written =
        std::fs::write(&partial, json).and_then(|()| std::fs::rename(&partial, dir.join(MANIFEST)));
    if written.is_err() {
        let _ = std::fs::remove_file(&partial);
    }
    written.map_err(|e| Error::io(format_args!("checkpoint {}", dir.display()), e))?;
    Saved::written(dir, manifest)
}

/// Copies the checkpoint in `src` to another folder `dst` with its manifest changed by
/// `edit`, atomically as [`save`] writes.
pub fn copy_as(src: &Path, dst: &Path, edit: impl FnOnce(&mut Manifest)) -> Result<Saved> {
    let mut manifest = read_manifest(src)?;
    edit(&mut manifest);
    write_folder(dst, "checkpoint", |partial| {
        let optional = OPTIONAL.into_iter().filter(|name| src.join(name).exists());
        for name in [ACTOR, CRITIC, TARGET].into_iter().chain(optional) {
            std::fs::copy(src.join(name), partial.join(name))
                .map_err(|e| Error::io(format_args!("checkpoint {}", partial.display()), e))?;
        }
        write_manifest(&manifest, partial)
    })?;
    Saved::written(dst, manifest)
}

/// sha256 (hex) over a checkpoint folder's files, in a fixed order, and their total bytes.
/// Recorded when the checkpoint is registered and checked whenever it is loaded.
pub fn digest(dir: &Path) -> Result<(String, u64)> {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    let mut bytes = 0u64;
    // The optional files count where present, so that a checkpoint without them has the
    // digest it always had.
    let optional = OPTIONAL.into_iter().filter(|name| dir.join(name).exists());
    for name in [MANIFEST, ACTOR, CRITIC, TARGET].into_iter().chain(optional) {
        let data = std::fs::read(dir.join(name)).map_err(|e| io(e, &dir.join(name)))?;
        h.update(name.as_bytes());
        h.update((data.len() as u64).to_le_bytes());
        h.update(&data);
        bytes += data.len() as u64;
    }
    Ok((hex::encode(h.finalize()), bytes))
}

/// Reads a checkpoint back into a learner on `device`.
pub fn load(dir: &Path, device: Device) -> Result<(Learner, Manifest)> {
    let bytes = std::fs::read(dir.join(MANIFEST))
        .map_err(|e| Error::NotFound(format!("checkpoint {} ({e})", dir.display())))?;
    let manifest: Manifest = serde_json::from_slice(&bytes).map_err(|e| io(e, dir))?;
    let mut learner = Learner::new(
        manifest.learner.clone(),
        manifest.env.observation_size,
        manifest.env.action_size,
        manifest.mean_confidence,
        device,
        0,
    )?;
    let read = |name: &str| -> Result<std::collections::HashMap<String, tch::Tensor>> {
        let tensors = tch::Tensor::read_safetensors(dir.join(name)).map_err(|e| io(e, dir))?;
        Ok(tensors.into_iter().map(|(n, t)| (n, t.to_device(device))).collect())
    };
    let mut nets = vec![
        (&learner.actor_params, ACTOR),
        (&learner.critic_params, CRITIC),
        (&learner.target_params, TARGET),
    ];
    if let Some(average) = &learner.average_params {
        nets.push((average, AVERAGE));
    }
    for (params, name) in nets {
        params.load("", &read(name)?).map_err(|e| io(format_args!("{name}: {e}"), dir))?;
    }
    if manifest.learner.obs_norm {
        let norm = super::learner::ObsNorm::from_named(&read(OBS_NORM)?)
            .ok_or_else(|| io(format_args!("{OBS_NORM}: no mean or std"), dir))?;
        learner.set_obs_norm(norm);
    }
    Ok((learner, manifest))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::learner::random_batch;
    use crate::learn::objectives::Algorithm;

    #[test]
    fn a_saved_learner_loads_back_to_bit_identical_actions_and_values() {
        tch::manual_seed(3);
        let config = LearnerConfig {
            hidden: vec![32, 32],
            batch: 16,
            ..LearnerConfig::new(Algorithm::CiqlA)
        };
        let mut learner = Learner::new(config.clone(), 50, 7, 0.6, Device::Cpu, 0).unwrap();
        for _ in 0..10 {
            learner.update(
                &random_batch(16, 50, 7, Device::Cpu),
                &random_batch(16, 50, 7, Device::Cpu),
            );
        }
        let env = crate::sim::registry::spec("iiwa-lift-v1").unwrap();
        let manifest = Manifest {
            learner: config,
            env,
            mean_confidence: 0.6,
            updates: 10,
            success_rate: None,
            tested: None,
        };
        let dir = tempfile::tempdir().unwrap();
        save(&learner, &manifest, &dir.path().join("ckpt")).unwrap();
        let (loaded, read) = load(&dir.path().join("ckpt"), Device::Cpu).unwrap();
        assert_eq!(read, manifest);
        let obs: Vec<f32> = (0..150).map(|i| (i as f32 * 0.37).sin()).collect();
        assert_eq!(learner.act_mean(&obs), loaded.act_mean(&obs));
        let o = tch::Tensor::from_slice(&obs).reshape([3, 50]);
        let a = tch::Tensor::zeros([3, 7], (tch::Kind::Float, Device::Cpu));
        let q = |l: &Learner| Vec::<f32>::try_from(l.q_values(&o, &a).view([-1])).unwrap();
        assert_eq!(q(&learner), q(&loaded));
        assert!(!dir.path().join("ckpt.partial").exists());
        let (sha, bytes) = digest(&dir.path().join("ckpt")).unwrap();
        assert_eq!(sha.len(), 64);
        assert!(bytes > 0);
        std::fs::write(dir.path().join("ckpt").join(MANIFEST), b"{}").unwrap();
        assert_ne!(digest(&dir.path().join("ckpt")).unwrap().0, sha);
    }
}
