//! Export: a checkpoint as files that run without ciqld, on the robot's own computer. One
//! folder, written atomically (a failure leaves nothing):
//! - `actor.onnx`: observation in, the deterministic action out, as Act answers it;
//! - `actor_sampled.onnx`: observation and standard normal noise in, the sampled action out;
//! - `critic.onnx` (with the reward): observation and action in, Q out; the recovered reward
//!   is r(s, a, s') = Q(s, a) - gamma V(s'), V(s') = Q(s', a') - alpha log pi(a'|s') with a'
//!   drawn from the actor at s' (`policy.json` carries gamma and alpha);
//! - `actor.safetensors` (and `critic.safetensors`, `obs_norm.safetensors`): the same weights;
//! - `policy.json`: the spaces (the Envs description), the algorithm and its settings, where
//!   it came from (job, datasets' sha256, the checkpoint's sha256), the exporter's version,
//!   and the sha256 of every other file, by which a reader refuses a changed one.
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::learn::checkpoint;
use crate::sim::registry::{self, EnvSpec};

pub mod graph;

/// ONNX's messages, generated from the vendored onnx.proto (ONNX 1.17.0).
#[allow(clippy::all, missing_docs)]
pub mod onnx_pb {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

/// The formats `--format` names.
pub const FORMATS: [&str; 2] = ["onnx", "safetensors"];

/// What to write.
#[derive(Debug, Clone)]
pub struct Options {
    /// "onnx" (the graphs and the weights) or "safetensors" (the weights alone).
    pub format: String,
    /// The critic too (its graph where ONNX), for the recovered reward.
    pub reward: bool,
    /// Where the checkpoint came from, for `policy.json`.
    pub provenance: Provenance,
}

/// Where an exported checkpoint came from (what the store knows; empty offline).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Provenance {
    pub policy_id: Option<i64>,
    pub job_id: Option<i64>,
    /// "best", "last" or the update of a screened checkpoint.
    pub checkpoint: Option<String>,
    /// Each training dataset's content sha256.
    pub dataset_sha256: Vec<String>,
}

#[derive(Serialize)]
struct PolicyJson<'a> {
    format: &'a str,
    exporter: String,
    onnx_opset: Option<i64>,
    env: EnvSpec,
    algorithm: String,
    settings: &'a crate::learn::learner::LearnerConfig,
    gamma: f64,
    alpha_ent: f64,
    updates: usize,
    tested: Option<crate::learn::evaluate::Evaluation>,
    provenance: &'a Provenance,
    checkpoint_sha256: String,
    inputs: BTreeMap<&'a str, String>,
    outputs: BTreeMap<&'a str, String>,
    /// sha256 (hex) of every other file of the folder, by name.
    files: BTreeMap<String, String>,
}

fn float_rows(t: &tch::Tensor) -> Result<graph::Matrix> {
    let t = t.to_kind(tch::Kind::Float).to_device(tch::Device::Cpu).contiguous();
    let size = t.size();
    let (rows, cols) = match size.as_slice() {
        [n] => (1, *n as usize),
        [r, c] => (*r as usize, *c as usize),
        other => return Err(Error::Internal(anyhow::anyhow!("a weight of shape {other:?}"))),
    };
    let data = Vec::<f32>::try_from(&t.view([-1]))
        .map_err(|e| Error::Internal(anyhow::anyhow!("reading weights: {e}")))?;
    Ok(graph::Matrix { rows, cols, data })
}

fn named(tensors: &[(String, tch::Tensor)]) -> Result<graph::Named> {
    tensors.iter().map(|(n, t)| Ok((n.clone(), float_rows(t)?))).collect()
}

fn hex_sha256(data: &[u8]) -> String {
    hex::encode(Sha256::digest(data))
}

/// Writes `data` as the file `name` of the folder `dir`, recording its sha256 in `files`.
fn put(dir: &Path, files: &mut BTreeMap<String, String>, name: &str, data: &[u8]) -> Result<()> {
    std::fs::write(dir.join(name), data)
        .map_err(|e| Error::io(format_args!("export {}", dir.display()), e))?;
    files.insert(name.to_owned(), hex_sha256(data));
    Ok(())
}

/// Writes `tensors` as the safetensors file `name` of `dir` (libtorch's writer), recording
/// its sha256 in `files`.
fn put_safetensors(
    dir: &Path,
    files: &mut BTreeMap<String, String>,
    name: &str,
    tensors: &[(String, tch::Tensor)],
) -> Result<()> {
    let path = dir.join(name);
    tch::Tensor::write_safetensors(tensors, &path)
        .map_err(|e| Error::native(format_args!("export {}", path.display()), e))?;
    let data = std::fs::read(&path)
        .map_err(|e| Error::io(format_args!("export {}", path.display()), e))?;
    files.insert(name.to_owned(), hex_sha256(&data));
    Ok(())
}

/// Exports the checkpoint in `checkpoint_dir` into the new folder `out` (refused, naming
/// `out`, where it exists).
pub fn export(checkpoint_dir: &Path, out: &Path, options: &Options) -> Result<()> {
    if !FORMATS.contains(&options.format.as_str()) {
        return Err(Error::invalid(
            "format",
            format!(
                "{}: the formats written are {}",
                crate::error::quote(&options.format),
                FORMATS.join(", ")
            ),
        ));
    }
    if out.exists() {
        return Err(Error::AlreadyExists(format!(
            "out: {} (export writes a new folder; remove it or name another)",
            out.display()
        )));
    }
    let saved = checkpoint::Saved::read(checkpoint_dir)?;
    let (learner, manifest) = checkpoint::load(checkpoint_dir, tch::Device::Cpu)?;
    let config = &manifest.learner;
    let actor_named = learner.average_params.as_ref().unwrap_or(&learner.actor_params).named();
    let critic_named = learner.critic_params.named();
    let norm = learner.obs_norm.as_ref().map(|n| n.named());
    let shape = graph::Shape {
        obs: manifest.env.observation_size,
        act: manifest.env.action_size,
        hidden: config.hidden.iter().map(|h| *h as usize).collect(),
        log_std_bounds: config.log_std_bounds,
        q_bound: config.bounded_q.then(|| 1.0 / (1.0 - config.gamma)),
    };
    let norm_rows = match &norm {
        Some(t) => {
            let get = |name: &str| -> Result<Vec<f32>> {
                let (_, tensor) = t
                    .iter()
                    .find(|(n, _)| n == name)
                    .ok_or_else(|| Error::Internal(anyhow::anyhow!("obs_norm without {name}")))?;
                Ok(float_rows(tensor)?.data)
            };
            Some(graph::Norm { mean: get("mean")?, std: get("std")? })
        }
        None => None,
    };
    let onnx = options.format == "onnx";
    let env = registry::spec(&manifest.env.id).unwrap_or_else(|_| manifest.env.clone());
    checkpoint::write_folder(out, "export", |dir| {
        let mut files = BTreeMap::new();
        put_safetensors(dir, &mut files, "actor.safetensors", &actor_named)?;
        if options.reward {
            put_safetensors(dir, &mut files, "critic.safetensors", &critic_named)?;
        }
        if let Some(t) = &norm {
            put_safetensors(dir, &mut files, "obs_norm.safetensors", t)?;
        }
        let (mut inputs, mut outputs) = (BTreeMap::new(), BTreeMap::new());
        if onnx {
            let actor = named(&actor_named)?;
            let deterministic = graph::actor(&shape, &actor, norm_rows.as_ref(), false)?;
            put(dir, &mut files, "actor.onnx", &deterministic)?;
            let sampled = graph::actor(&shape, &actor, norm_rows.as_ref(), true)?;
            put(dir, &mut files, "actor_sampled.onnx", &sampled)?;
            inputs.insert("observation", format!("float32 [batch, {}]", shape.obs));
            inputs.insert("noise", format!("float32 [batch, {}] (actor_sampled.onnx)", shape.act));
            outputs.insert("action", format!("float32 [batch, {}] in [-1, 1]", shape.act));
            if options.reward {
                let nets = if config.twin_critic { 2 } else { 1 };
                let critic = named(&critic_named)?;
                let graph = graph::critic(&shape, &critic, norm_rows.as_ref(), nets)?;
                put(dir, &mut files, "critic.onnx", &graph)?;
                inputs.insert("action", format!("float32 [batch, {}] (critic.onnx)", shape.act));
                outputs.insert("q", "float32 [batch, 1] (critic.onnx)".to_owned());
            }
        }
        let json = PolicyJson {
            format: &options.format,
            exporter: format!("ciqld {}", crate::VERSION),
            onnx_opset: onnx.then_some(graph::OPSET),
            env: env.clone(),
            algorithm: config.algorithm.name().to_owned(),
            settings: config,
            gamma: config.gamma,
            alpha_ent: learner.alpha_ent(),
            updates: manifest.updates,
            tested: manifest.tested,
            provenance: &options.provenance,
            checkpoint_sha256: saved.sha256.clone(),
            inputs,
            outputs,
            files,
        };
        let text = serde_json::to_vec_pretty(&json)
            .map_err(|e| Error::Internal(anyhow::anyhow!("policy.json: {e}")))?;
        std::fs::write(dir.join("policy.json"), text)
            .map_err(|e| Error::io(format_args!("export {}", dir.display()), e))
    })
}

/// The files of an exported folder whose sha256 differs from `policy.json`'s (empty: every
/// file is as exported). A missing file counts as changed.
pub fn changed_files(dir: &Path) -> Result<Vec<String>> {
    let text = std::fs::read(dir.join("policy.json"))
        .map_err(|e| Error::NotFound(format!("{}/policy.json ({e})", dir.display())))?;
    #[derive(serde::Deserialize)]
    struct Files {
        files: HashMap<String, String>,
    }
    let files: Files =
        serde_json::from_slice(&text).map_err(|e| Error::invalid("policy.json", e.to_string()))?;
    let mut changed: Vec<String> = files
        .files
        .into_iter()
        .filter(|(name, sha)| {
            std::fs::read(dir.join(name)).map(|d| hex_sha256(&d) != *sha).unwrap_or(true)
        })
        .map(|(name, _)| name)
        .collect();
    changed.sort();
    Ok(changed)
}

#[cfg(test)]
mod tests {
    use tch::{Device, Kind, Tensor};
    use tract_onnx::prelude::*;

    use super::*;
    use crate::learn::checkpoint::{Manifest, save};
    use crate::learn::learner::{Learner, LearnerConfig, ObsNorm, random_batch};
    use crate::learn::objectives::Algorithm;

    /// A learner after a few updates (weights off their initial values), saved.
    fn checkpoint(config: LearnerConfig, dir: &Path) -> Learner {
        tch::manual_seed(11);
        let mut learner = Learner::new(config.clone(), 50, 7, 0.6, Device::Cpu, 5).unwrap();
        if config.obs_norm {
            let mean: Vec<f32> = (0..50).map(|i| (i as f32 * 0.1).sin()).collect();
            let std: Vec<f32> = (0..50).map(|i| 0.5 + (i % 5) as f32 * 0.3).collect();
            learner.set_obs_norm(ObsNorm::new(&mean, &std, Device::Cpu));
        }
        for _ in 0..20 {
            let (e, a) =
                (random_batch(32, 50, 7, Device::Cpu), random_batch(32, 50, 7, Device::Cpu));
            learner.update(&e, &a);
        }
        let manifest = Manifest {
            learner: config,
            env: registry::spec("iiwa-lift-v1").unwrap(),
            mean_confidence: 0.6,
            updates: 20,
            success_rate: None,
            tested: None,
        };
        save(&learner, &manifest, dir).unwrap();
        learner
    }

    fn run(path: &Path, inputs: Vec<(Vec<f32>, usize)>, rows: usize) -> Vec<f32> {
        let mut model = tract_onnx::onnx().model_for_path(path).unwrap();
        for (i, (_, width)) in inputs.iter().enumerate() {
            model = model.with_input_fact(i, f32::fact([rows, *width]).into()).unwrap();
        }
        let plan = model.into_optimized().unwrap().into_runnable().unwrap();
        let values: TVec<TValue> = inputs
            .into_iter()
            .map(|(data, width)| {
                tract_ndarray::Array2::from_shape_vec((rows, width), data)
                    .unwrap()
                    .into_tensor()
                    .into()
            })
            .collect();
        let out = plan.run(values).unwrap();
        out[0].to_plain_array_view::<f32>().unwrap().iter().copied().collect()
    }

    /// 1000 observations inside the bounds ([-1e6, 1e6]; spread as a Lift observation is).
    fn observations(n: usize) -> Vec<f32> {
        let t = Tensor::randn([n as i64, 50], (Kind::Float, Device::Cpu)) * 0.5;
        Vec::<f32>::try_from(t.view([-1])).unwrap()
    }

    /// For each variant of the networks (plain; twin, bounded, normalised, averaged), tract
    /// runs the exported actor to Act's actions within 1e-5 and the critic to the learner's Q
    /// within 1e-4 relative; the sampled actor at zero noise is the deterministic one.
    #[test]
    fn exported_graphs_run_by_tract_equal_act_and_q() {
        let plain = LearnerConfig { hidden: vec![64, 64], ..LearnerConfig::new(Algorithm::CiqlA) };
        let levers = LearnerConfig {
            twin_critic: true,
            bounded_q: true,
            obs_norm: true,
            actor_polyak: 0.05,
            ..plain.clone()
        };
        for config in [plain, levers] {
            let dir = tempfile::tempdir().unwrap();
            let learner = checkpoint(config.clone(), &dir.path().join("ckpt"));
            let out = dir.path().join("export");
            let options =
                Options { format: "onnx".into(), reward: true, provenance: Provenance::default() };
            export(&dir.path().join("ckpt"), &out, &options).unwrap();
            assert!(changed_files(&out).unwrap().is_empty());

            let n = 1000;
            let obs = observations(n);
            let act = learner.act_mean(&obs);
            let onnx = run(&out.join("actor.onnx"), vec![(obs.clone(), 50)], n);
            let worst = act.iter().zip(&onnx).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst <= 1e-5, "{config:?}: actions differ by {worst}");
            let zero = run(
                &out.join("actor_sampled.onnx"),
                vec![(obs.clone(), 50), (vec![0.0; n * 7], 7)],
                n,
            );
            assert_eq!(zero, onnx);

            let o = Tensor::from_slice(&obs).reshape([n as i64, 50]);
            let a = Tensor::from_slice(&act).reshape([n as i64, 7]);
            let q = Vec::<f32>::try_from(learner.q_values(&o, &a).view([-1])).unwrap();
            let q_onnx = run(&out.join("critic.onnx"), vec![(obs, 50), (act, 7)], n);
            let rel = q
                .iter()
                .zip(&q_onnx)
                .map(|(x, y)| (x - y).abs() / x.abs().max(1e-3))
                .fold(0.0f32, f32::max);
            assert!(rel <= 1e-4, "{config:?}: Q differs by {rel} relative");
        }
    }

    #[test]
    fn a_changed_file_an_existing_folder_and_an_unknown_format_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let config = LearnerConfig { hidden: vec![16, 16], ..LearnerConfig::new(Algorithm::CiqlA) };
        checkpoint(config, &dir.path().join("ckpt"));
        let (ckpt, out) = (dir.path().join("ckpt"), dir.path().join("export"));
        let options = |format: &str| Options {
            format: format.into(),
            reward: false,
            provenance: Provenance::default(),
        };
        let err = export(&ckpt, &out, &options("tflite")).unwrap_err().to_string();
        assert!(
            err.starts_with("format: \"tflite\": the formats written are onnx, safetensors"),
            "{err}"
        );
        assert!(!out.exists());
        export(&ckpt, &out, &options("onnx")).unwrap();
        assert!(!out.join("critic.onnx").exists());
        let err = export(&ckpt, &out, &options("onnx")).unwrap_err();
        assert!(
            matches!(err, Error::AlreadyExists(_)) && err.to_string().starts_with("out: "),
            "{err}"
        );
        let mut bytes = std::fs::read(out.join("actor.onnx")).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(out.join("actor.onnx"), bytes).unwrap();
        assert_eq!(changed_files(&out).unwrap(), vec!["actor.onnx".to_owned()]);
        let err = export(&dir.path().join("nothing"), &dir.path().join("e2"), &options("onnx"))
            .unwrap_err();
        assert!(!dir.path().join("e2").exists(), "{err}");
        let weights = dir.path().join("weights");
        export(&ckpt, &weights, &options("safetensors")).unwrap();
        assert!(weights.join("actor.safetensors").exists() && !weights.join("actor.onnx").exists());
    }
}
