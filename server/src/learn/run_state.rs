//! A whole run saved for resuming (`out/resume`): the learner's tensors, the replay
//! buffer and what else the loop needs ([`RunState`]), written atomically.
use std::path::Path;

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::buffer::ReplayBuffer;
use super::checkpoint;
use super::config::TrainConfig;
use super::learner::Learner;
use super::train::TrainOutcome;
use crate::error::Result;

/// What, beside the learner's tensors and the replay buffer, a resumed run needs.
#[derive(Serialize, Deserialize)]
pub(crate) struct RunState {
    pub(crate) config: TrainConfig,
    pub(crate) step: usize,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) noise: ChaCha8Rng,
    pub(crate) env: crate::sim::env::EnvSnapshot,
    pub(crate) obs: Vec<f64>,
    pub(crate) episode_seed: u64,
    pub(crate) outcome: TrainOutcome,
    /// The acting policy's noise (absent in runs saved before it had its own stream).
    #[serde(default)]
    pub(crate) act_noise: Option<ChaCha8Rng>,
}

pub(crate) const RUN_STATE: &str = "run.json";
const RUN_TENSORS: &str = "tensors.safetensors";

pub(crate) fn save_run(
    dir: &Path,
    state: &RunState,
    learner: &Learner,
    agent: &ReplayBuffer,
) -> Result<()> {
    let what = || format!("saving the run in {}", dir.display());
    checkpoint::write_folder(dir, "the saved run", |partial| {
        let mut tensors = learner.state_tensors();
        tensors.extend(agent.to_tensors());
        tch::Tensor::write_safetensors(&tensors, partial.join(RUN_TENSORS))
            .map_err(|e| crate::error::Error::native(what(), e))?;
        let json = serde_json::to_vec(state)
            .map_err(|e| crate::error::Error::Internal(anyhow::anyhow!("{}: {e}", what())))?;
        std::fs::write(partial.join(RUN_STATE), json)
            .map_err(|e| crate::error::Error::io(what(), e))
    })
}

/// Removes the half-written saves (`resume.partial`, `best.partial`, ...) in the job folder
/// `out`: a process that died while saving leaves them; the whole save before it is beside
/// them. Only the worker that holds the job calls it (another may share the folder).
pub fn remove_partial_saves_of(out: &Path) {
    let Ok(entries) = std::fs::read_dir(out) else { return };
    for entry in entries.flatten() {
        if entry.path().extension().is_some_and(|e| e == "partial") {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// The update a run saved in `out/resume` stopped at, if one is saved there.
pub fn saved_run_step(out: &Path) -> Option<usize> {
    let bytes = std::fs::read(out.join("resume").join(RUN_STATE)).ok()?;
    let value: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    value["step"].as_u64().map(|s| s as usize)
}

pub(crate) fn load_run(
    dir: &Path,
) -> Result<(RunState, std::collections::HashMap<String, tch::Tensor>)> {
    let err = |e: &dyn std::fmt::Display| {
        crate::error::Error::FailedPrecondition(format!(
            "the saved run in {} does not load: {e}",
            dir.display()
        ))
    };
    let state: RunState =
        serde_json::from_slice(&std::fs::read(dir.join(RUN_STATE)).map_err(|e| err(&e))?)
            .map_err(|e| err(&e))?;
    let tensors = tch::Tensor::read_safetensors(dir.join(RUN_TENSORS))
        .map_err(|e| err(&e))?
        .into_iter()
        .collect();
    Ok((state, tensors))
}
