//! The simulation domain: MuJoCo scenes of the KUKA IIWA with a Robotiq 140 gripper, the
//! OSC_POSE controller and gripper command robosuite applies, and the tasks on top.
//! No tonic or sqlx types here; every MuJoCo call blocks, so callers run it off the async
//! executor.
//!
//! - [`scene`]: compiled models (recorded robosuite MJCF remapped to the installed assets).
//! - [`robot`]: where the arm and gripper live in a model, looked up by name.
//! - [`osc`], [`gripper`]: the controllers, pure math.
//! - [`env`]: the base (stepping, frame skip, control rate) and the [`env::Task`] trait.
//! - [`lift`], [`stack`]: the tasks, one file each.
//! - [`registry`]: environments by name and version, and the spec the rest of the system reads.
//! - [`pool`]: several environments stepping in parallel over one compiled model.
//! - [`bench`]: environment steps per second, single and parallel.

pub mod bench;
pub mod env;
pub mod gripper;
pub mod lift;
pub mod osc;
pub mod pool;
pub mod registry;
pub mod robot;
pub mod scene;
pub mod stack;

/// Numbers in one action of every ciql environment (the OSC_POSE controller and the
/// gripper): `[dx, dy, dz, droll, dpitch, dyaw, grip]`. Specs report it as `action_size`.
pub const ACTION_SIZE: usize = 7;

/// One action, each number in [-1, 1].
pub type Action = [f64; ACTION_SIZE];
