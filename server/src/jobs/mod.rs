//! Training jobs: the events a job emits, and the scheduler that runs a bounded number of
//! them at a time on their own threads, persists every event, honours cancellation at the
//! next update, and after a crash or restart resumes interrupted jobs from their saved run.
//! Talks to the store and the learning domain; knows nothing of gRPC.

mod events;
pub mod follow;
pub mod hub;
pub mod pace;
pub mod plan;
pub mod report;
mod scheduler;
mod state;
pub mod sweep;

pub use events::Event;
pub use scheduler::{Scheduler, SchedulerConfig};
pub use state::JobState;
