//! Following a job: the job as it is, then its stored events in order, live, until its last.
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::mpsc;

use super::{Event, Scheduler};
use crate::error::Result;
use crate::store::{EventRow, JobRow, Store};

/// Events read from the store per round while catching up.
pub const CATCH_UP_PAGE: u32 = 500;

/// What a follower receives: first the job, then each event once, in order.
#[derive(Debug, Clone)]
pub enum Followed {
    Job(Box<JobRow>),
    Event(EventRow),
}

/// Follows job `id` from after event `after_seq`: the receiver gets the job, its stored
/// events after `after_seq`, then each new one as it is stored, and ends after the job's
/// `Finished` event (at once when the job ended at or before `after_seq`) or when dropped.
/// The database is read at the start and again only if the follower fell behind the live
/// channel; a live event costs it nothing.
pub async fn follow(
    store: Store,
    scheduler: &Scheduler,
    id: i64,
    after_seq: i64,
) -> Result<mpsc::Receiver<Result<Followed>>> {
    // Subscribed before the job and its past events are read: an event stored after the
    // reads arrives live, one stored before is in the reads.
    let mut live = scheduler.subscribe_job(id);
    let job = store.job(id).await?;
    let (tx, rx) = mpsc::channel(64);
    tokio::spawn(async move {
        let (finished_before, last_seq) = (job.state.is_finished(), job.last_seq);
        if tx.send(Ok(Followed::Job(Box::new(job)))).await.is_err() {
            return;
        }
        // Sends `row` unless seen; whether following is over (the job's last event went,
        // or the follower left).
        let send = async |row: EventRow, last: &mut i64| -> bool {
            if row.seq <= *last {
                return false;
            }
            *last = row.seq;
            let finished = matches!(row.body, Event::Finished { .. });
            tx.send(Ok(Followed::Event(row))).await.is_err() || finished
        };
        let mut last = after_seq;
        let mut catch_up = true;
        loop {
            // From the store: at the start, and after falling behind the live channel.
            while catch_up {
                let page = match store.job_events(id, last, CATCH_UP_PAGE).await {
                    Ok(page) => page,
                    Err(e) => return drop(tx.send(Err(e)).await),
                };
                catch_up = page.len() as u32 == CATCH_UP_PAGE;
                for row in page {
                    if send(row, &mut last).await {
                        return;
                    }
                }
            }
            // A job that ended at or before `after_seq` has nothing more to say.
            if finished_before && last_seq <= last {
                return;
            }
            tokio::select! {
                received = live.recv() => match received {
                    // A gap means events this follower has not seen: read them.
                    Ok(row) if row.seq > last + 1 => catch_up = true,
                    Ok(row) => {
                        if send(row, &mut last).await {
                            return;
                        }
                    }
                    Err(RecvError::Lagged(_)) => catch_up = true,
                    Err(RecvError::Closed) => return,
                },
                () = tx.closed() => return,
            }
        }
    });
    Ok(rx)
}
