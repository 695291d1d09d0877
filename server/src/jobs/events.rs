//! The events of a job, stored as JSON (one row each, numbered per job).
use serde::{Deserialize, Serialize};

use super::JobState;
use crate::learn::learner::UpdateMetrics;
use crate::learn::precision::Precision;
use crate::learn::train::Evaluation;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Event {
    /// A (re)start: attempt 1 is the first; resumed_from_step is 0 for a fresh start.
    /// `precision`, `overlap` and `threads` say how the updates run (absent from events
    /// stored by older servers).
    Started {
        /// The worker that runs this attempt (absent from events of older servers).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        worker: Option<String>,
        attempt: u32,
        resumed_from_step: u64,
        #[serde(default)]
        precision: Option<Precision>,
        #[serde(default)]
        overlap: bool,
        #[serde(default)]
        threads: u32,
    },
    Progress {
        step: u64,
        updates: u64,
        losses: UpdateMetrics,
        updates_per_sec: f64,
        eta_s: f64,
    },
    /// A periodic evaluation (stored by servers before screening replaced it).
    Evaluated {
        step: u64,
        evaluation: Evaluation,
    },
    /// A screening evaluation; `kept`: its checkpoint is among the best kept so far.
    Screened {
        step: u64,
        evaluation: Evaluation,
        kept: bool,
    },
    /// The updates stopped at `step`, `patience` past the best screening (`best_step`)
    /// without a better one; the re-tests follow.
    StoppedEarly {
        step: u64,
        best_step: u64,
        patience: u64,
    },
    /// A kept checkpoint (or the last) re-tested: pooled, and per test seed.
    Tested {
        step: u64,
        last: bool,
        evaluation: Evaluation,
        seeds: Vec<Evaluation>,
    },
    /// `best`, `last`, or `resume` (the whole run, for resuming).
    Checkpoint {
        step: u64,
        kind: String,
    },
    /// Put on hold: at once for a queued job, after its run was saved for a running one
    /// (`step`: the update it resumes after). It waits in the queue until released.
    Held {
        step: u64,
    },
    /// Released from hold: back in the queue, to be claimed (and resumed) as any other.
    Released,
    Finished {
        state: JobState,
        message: String,
        policy_id: Option<i64>,
    },
    /// A stored event this build cannot read back (never written as such): reported to
    /// Watch as what it is, with the reason, instead of failing the stream.
    Unreadable {
        reason: String,
    },
}

impl Event {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("events serialise")
    }

    pub fn from_json(body: &str) -> crate::error::Result<Self> {
        serde_json::from_str(body).map_err(|e| {
            crate::error::Error::Internal(anyhow::anyhow!("stored job event {body:?}: {e}"))
        })
    }

    /// A stored body as the event it is, or [`Event::Unreadable`] with the reason.
    pub fn from_value(body: serde_json::Value) -> Self {
        match serde_json::from_value::<Self>(body.clone()) {
            Ok(event) => event,
            Err(e) => {
                let text = body.to_string();
                tracing::warn!(error = %e, body = %crate::error::quote(&text), "a stored job event cannot be read");
                Self::Unreadable { reason: format!("{e} in {}", crate::error::quote(&text)) }
            }
        }
    }

    pub fn cancelled_while_queued() -> Self {
        Self::Finished {
            state: JobState::Cancelled,
            message: "cancelled before it started".to_owned(),
            policy_id: None,
        }
    }
}
