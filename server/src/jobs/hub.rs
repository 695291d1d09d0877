//! Stored events, fanned out live: one `tokio::sync::broadcast` channel per watched job.
//! The scheduler publishes each event after the store has it; a watcher subscribes before
//! it reads the job's past events from the store, so between the two it misses nothing, and
//! following a job costs the database nothing per event beyond the event's own insert.
use std::collections::HashMap;
use std::sync::Mutex;

use tokio::sync::broadcast;

use crate::store::EventRow;

/// Events a slow watcher may fall behind by before it must catch up from the store.
pub const LIVE_EVENTS: usize = 256;

/// The live events of every job someone watches, each job's with the newest sequence
/// number handed out (an event arriving twice, from this process's scheduler and from the
/// database's notification, goes out once).
#[derive(Debug, Default)]
pub struct EventHub {
    jobs: Mutex<HashMap<i64, (broadcast::Sender<EventRow>, i64)>>,
}

impl EventHub {
    /// Events of job `id` published from now on.
    pub fn subscribe(&self, id: i64) -> broadcast::Receiver<EventRow> {
        let mut jobs = self.jobs.lock().expect("event hub");
        jobs.entry(id).or_insert_with(|| (broadcast::channel(LIVE_EVENTS).0, 0)).0.subscribe()
    }

    /// The newest sequence number handed to job `id`'s watchers, when someone watches it.
    pub fn newest(&self, id: i64) -> Option<i64> {
        self.jobs.lock().expect("event hub").get(&id).map(|(_, newest)| *newest)
    }

    /// The watched jobs and the newest sequence number each was handed.
    pub fn watched(&self) -> Vec<(i64, i64)> {
        self.jobs
            .lock()
            .expect("event hub")
            .iter()
            .map(|(id, (_, newest))| (*id, *newest))
            .collect()
    }

    /// Hands a stored event to the job's watchers (if any); channels nobody listens to any
    /// more are dropped here.
    pub fn publish(&self, event: &EventRow) {
        let mut jobs = self.jobs.lock().expect("event hub");
        if let Some((sender, newest)) = jobs.get_mut(&event.job_id)
            && event.seq > *newest
        {
            *newest = event.seq;
            let _ = sender.send(event.clone());
        }
        jobs.retain(|_, (s, _)| s.receiver_count() > 0);
    }

    /// Jobs with a live channel (for tests and metrics).
    pub fn watched_jobs(&self) -> usize {
        self.jobs.lock().expect("event hub").len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::jobs::Event;

    fn row(job_id: i64, seq: i64) -> EventRow {
        EventRow {
            job_id,
            seq,
            at: String::new(),
            body: Event::Checkpoint { step: seq as u64, kind: "last".into() },
        }
    }

    #[tokio::test]
    async fn watchers_get_their_jobs_events_and_idle_channels_go() {
        let hub = EventHub::default();
        let (mut a1, mut a2, b) = (hub.subscribe(1), hub.subscribe(1), hub.subscribe(2));
        hub.publish(&row(1, 1));
        hub.publish(&row(3, 1));
        assert_eq!(a1.recv().await.unwrap().seq, 1);
        assert_eq!(a2.recv().await.unwrap(), row(1, 1));
        assert!(a1.try_recv().is_err(), "nothing of other jobs");
        hub.publish(&row(1, 1));
        assert!(a1.try_recv().is_err(), "an event published twice goes out once");
        assert_eq!(hub.newest(1), Some(1));
        drop(b);
        hub.publish(&row(2, 1));
        assert_eq!(hub.watched_jobs(), 1, "job 2's channel went with its last watcher");
        drop((a1, a2));
        hub.publish(&row(1, 2));
        assert_eq!(hub.watched_jobs(), 0);
    }
}
