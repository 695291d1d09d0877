//! Notifications of stored events and queued jobs between processes (PostgreSQL's
//! LISTEN/NOTIFY).
use super::super::Store;
use crate::error::Result;

use super::*;

/// What other processes on a shared PostgreSQL database tell this one, as their
/// transactions commit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Notice {
    /// Job `.0` stored its event `.1`.
    Event(i64, i64),
    /// Jobs were queued.
    Queued,
    /// The connection was lost: notices sent meanwhile are gone (catch up from the store).
    Lost,
}

/// The `ciql_job_events` and `ciql_jobs_queued` notifications.
pub struct Notifications {
    listener: sqlx::postgres::PgListener,
}

impl std::fmt::Debug for Notifications {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Notifications").finish_non_exhaustive()
    }
}

impl Notifications {
    /// The next notice (after [`Notice::Lost`], the next call reconnects).
    pub async fn next(&mut self) -> Result<Notice> {
        loop {
            let Some(n) = self.listener.try_recv().await? else { return Ok(Notice::Lost) };
            if n.channel() == QUEUED_CHANNEL {
                return Ok(Notice::Queued);
            }
            let parsed = n
                .payload()
                .split_once(':')
                .and_then(|(job, seq)| Some((job.parse::<i64>().ok()?, seq.parse::<i64>().ok()?)));
            match parsed {
                Some((job, seq)) => return Ok(Notice::Event(job, seq)),
                None => tracing::warn!(
                    payload = n.payload(),
                    "a job event notification that is not JOB:SEQ"
                ),
            }
        }
    }
}

impl Store {
    /// On PostgreSQL, a listener for what every process stores (events, queued jobs); on
    /// SQLite none (one process writes the file and knows what it wrote).
    pub async fn notifications(&self) -> Result<Option<Notifications>> {
        match &self.pool {
            super::super::Pool::Sqlite(_) => Ok(None),
            super::super::Pool::Postgres(p) => {
                let mut listener = sqlx::postgres::PgListener::connect_with(p).await?;
                listener.listen_all([EVENTS_CHANNEL, QUEUED_CHANNEL]).await?;
                Ok(Some(Notifications { listener }))
            }
        }
    }
}
