//! Demonstrations as data: trajectories of states and actions, and the file formats they
//! arrive in. No tonic or sqlx types here.
//!
//! - [`combine`]: which trajectories a combination of datasets takes.
//! - [`dataset`]: checks of demonstrations against an env before storing, length statistics.
//! - [`hdf5`]: reading untrusted HDF5: every array's shape checked before it is read.
//! - [`robomimic_hdf5`]: robomimic's HDF5 layout (observations split by key).
//! - [`robosuite_hdf5`]: robosuite's (and robomimic's) HDF5 layout of recorded demos.
//! - [`scripted`]: a scripted imperfect demonstrator (Better, Worse, Failed) with labels.
//! - [`parity`]: checks of the simulation against recorded robosuite data (observations,
//!   action replay).
//!
//! Trajectory (a demonstration in memory) is [`crate::trajectory`], below this module.

pub mod combine;
pub mod dataset;
pub mod hdf5;
pub mod parity;
pub mod robomimic_hdf5;
pub mod robosuite_hdf5;
pub mod scripted;

pub use crate::trajectory::Trajectory;

/// Reads an HDF5 file of recorded demonstrations in either layout: robomimic's (its
/// observations split by key, assembled into `spec`'s observation) or robosuite's. Every
/// array's declared shape is checked against `limits` before it is read; `stop` is asked
/// between demos (CANCELLED when it says so).
pub fn read_hdf5(
    path: &std::path::Path,
    spec: &crate::sim::registry::EnvSpec,
    limits: &dataset::Limits,
    stop: &dyn Fn() -> bool,
) -> crate::error::Result<robosuite_hdf5::RecordedFile> {
    if robomimic_hdf5::is_robomimic(path) {
        robomimic_hdf5::read(path, spec, limits, stop)
    } else {
        robosuite_hdf5::read_with(path, limits, None, stop)
    }
}
