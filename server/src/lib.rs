//! ciqld, the ciql server: stores demonstrations, trains policies with Confidence-based
//! Inverse soft-Q Learning in MuJoCo, and serves them over gRPC.
//!
//! # Layout
//! Adapters on the outside, the domain inside; the domain never sees tonic or sqlx types.
//! - [`bounds`] (domain): the range of every number a request may set, in one table.
//! - [`config`]: what `ciqld serve` is told (address, data folder), every field documented.
//! - [`error`]: the one domain error type; [`api::status`] maps it once onto gRPC codes.
//! - [`store`]: the database, SQLite in the data folder or PostgreSQL (`--database`). All SQL
//!   lives here, written once and compiled per database (`on_pool!`, [`store::Dialect`]
//!   where they differ); rows are read through `sqlx::FromRow` (structured columns as
//!   `Json<T>`, domain enums through `text_column!`); job leases and their fencing; the
//!   events' NOTIFY on PostgreSQL; migrations are the numbered files in `migrations/sqlite/`
//!   and `migrations/postgres/`, applied at start-up and pinned by checksum once landed.
//! - [`artifacts`]: where checkpoints and saved runs live, a folder or an S3-compatible
//!   bucket (`object_store`; one object per saved folder, one PUT, its sha256 checked).
//! - [`trajectory`] (domain): the in-memory [`trajectory::Trajectory`] (T + 1 observations
//!   around T actions), below both the demonstrations and the learners.
//! - [`sim`] (domain): the MuJoCo IIWA environments, the OSC_POSE controller and the tasks.
//! - [`demos`] (domain): the file formats demonstrations arrive in, the scripted
//!   demonstrator, and parity checks of the simulation against recorded robosuite data.
//! - [`learn`] (domain): confidence scoring, the learners (IQ-Learn, CIQL), presets and the
//!   one override type over them ([`learn::overrides::Overrides`]), training.
//! - [`jobs`] (orchestration: store and domain): job states and events, scoring a stored
//!   dataset, planning a job and a sweep's grid, the
//!   scheduler (claims under leases renewed by a heartbeat, takeover of expired ones), the
//!   per-job live event hub that job and sweep Watch follow (fed by this process's jobs and,
//!   on PostgreSQL, by other processes' through LISTEN/NOTIFY), and the sweep reports.
//! - [`video`] (domain): rollout and replay videos: MuJoCo's offscreen renderer on EGL,
//!   captions, H.264 MP4 (OpenH264 built from source); on a render thread of their own.
//! - [`serving`] (domain): loaded policies (single-flight loads, a bounded queue and an
//!   inference thread per checkpoint, batching concurrent calls).
//! - [`daemon`]: the server process as a library: [`Server::bind`] (folder lock, database,
//!   port) then [`Server::run`] until a shutdown future completes; [`serve`] does both;
//!   [`daemon::work`] is `ciqld worker` (jobs only, no gRPC).
//! - [`cli`]: ciqld's command line (`serve`, and the offline train, eval, env, demos and
//!   bench commands, one module each); `main.rs` only parses and calls it.
//! - [`api`]: the gRPC adapter: assembles the tonic server (health, reflection, ciql.v1
//!   services) and keeps each handler to validate, convert, call, map.

pub mod api;
pub mod artifacts;
pub mod bounds;
pub mod cli;
pub mod config;
pub mod daemon;
pub mod demos;
pub mod error;
pub mod export;
pub mod jobs;
pub mod learn;
pub mod serving;
pub mod sim;
pub mod store;
pub mod telemetry;
pub mod trajectory;
pub mod video;

pub use daemon::{Server, serve};

/// ciqld's own version, reported by `ciql.v1.System/GetInfo`.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The libtorch version this binary was built against (read from `$LIBTORCH/build-version`).
pub const LIBTORCH_VERSION: &str = env!("CIQL_LIBTORCH_VERSION");
