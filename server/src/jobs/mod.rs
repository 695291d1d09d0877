//! Training jobs: the events a job emits, and the scheduler that runs a bounded number of
//! them at a time on their own threads, persists every event, honours cancellation at the
//! next update, and after a crash or restart resumes interrupted jobs from their saved run.
//! This is the layer that orchestrates the store and the domain (learn, sim, demos): the
//! domain modules do not import the store; what they need from it comes in through here.
//! Knows nothing of gRPC.

mod events;
pub mod follow;
pub mod health;
pub mod hub;
pub mod pace;
pub mod plan;
mod progress;
pub mod report;
mod scheduler;
pub mod scoring;
mod state;
pub mod sweep;

pub use events::Event;
pub use scheduler::{Scheduler, SchedulerConfig};
pub use state::JobState;
