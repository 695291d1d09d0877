//! The learning domain: confidence scoring of demonstrations, and (on libtorch through tch)
//! the SAC actor, the Q critic and the four learners of the paper. No tonic or sqlx types;
//! libtorch calls block, so callers run them on their own threads.
//!
//! - [`confidence`]: noise-angle confidence per transition (pure math).
//! - [`nets`]: the actor and the critic, each network's parameters in one flat tensor.
//! - [`precision`]: float32 or bfloat16 matmuls in the update, and `auto`'s choice.
//! - [`objectives`]: the critic objectives of IQ-Learn, IQ-Learn(filter), CIQL-E, CIQL-A and
//!   the actor objective, term by term.
//! - [`adam`]: Adam with its moments as our own tensors (exact resume).
//! - [`learner`]: the update (critic, actor, temperature, target) and its settings.
//! - [`bench`]: updates per second of one full CIQL-A update.
//! - [`memory`]: allocator thresholds that keep freed tensor memory for the next update.
//! - [`buffer`]: the expert set with confidences and the agent replay ring.
//! - [`checkpoint`]: safetensors weights plus a JSON manifest.
//! - [`evaluate`]: success rates over batched episodes, with their Wilson intervals.
//! - [`protocol`]: screening, the kept checkpoints, the re-test and the best of it.
//! - [`overrides`]: a preset and the settings over it (a job's, or `ciqld train`'s flags).
//! - [`train`]: the online loop, screening, the re-test, best and last checkpoints.
//! - [`reward`]: recovered rewards, returns and the alignment report.

pub mod adam;
pub mod bench;
pub mod buffer;
pub mod checkpoint;
mod collect;
pub mod confidence;
pub mod config;
pub mod evaluate;
pub mod learner;
pub mod memory;
pub mod nets;
pub mod objectives;
pub mod overrides;
pub mod precision;
pub mod protocol;
pub mod reward;
mod run_state;
pub mod train;

/// A device by name: `cpu`, `cuda` or `cuda:N` (CUDA only where libtorch sees a GPU).
pub fn parse_device(name: &str) -> crate::error::Result<tch::Device> {
    use crate::error::Error;
    match name {
        "" | "cpu" => Ok(tch::Device::Cpu),
        cuda if cuda.starts_with("cuda") => {
            if !tch::Cuda::is_available() {
                return Err(Error::FailedPrecondition(format!(
                    "device {}: libtorch sees no CUDA device (install with CIQL_CUDA=1 make deps on a GPU host)",
                    crate::error::quote(name)
                )));
            }
            match cuda.strip_prefix("cuda:").map(str::parse::<usize>) {
                None => Ok(tch::Device::Cuda(0)),
                Some(Ok(i)) => Ok(tch::Device::Cuda(i)),
                Some(Err(_)) => Err(Error::invalid(
                    "device",
                    format!("{}: cuda:N needs a number", crate::error::quote(name)),
                )),
            }
        }
        other => Err(Error::invalid(
            "device",
            format!("{} is not cpu, cuda or cuda:N", crate::error::quote(other)),
        )),
    }
}
