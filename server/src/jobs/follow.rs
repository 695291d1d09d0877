//! Following a job (the job as it is, then its stored events in order, live, until its
//! last) and a sweep (its grid as it is, then again after each change, until every job
//! ended). Both learn of events from the scheduler's live channels, not by polling.
use std::collections::HashSet;
use std::pin::Pin;
use std::task::Poll;

use tokio::sync::broadcast::error::RecvError;
use tokio::sync::mpsc;
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::wrappers::errors::BroadcastStreamRecvError;
use tokio_stream::{Stream, StreamExt as _, StreamMap};

use super::{Event, Scheduler};
use crate::error::Result;
use crate::store::{EventRow, JobRow, Store, SweepRow};

/// Events read from the store per round while catching up.
pub const CATCH_UP_PAGE: u32 = 500;

/// What a follower receives: first the job, then each event once, in order.
#[derive(Debug, Clone)]
pub enum Followed {
    Job(Box<JobRow>),
    Event(Box<EventRow>),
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
            tx.send(Ok(Followed::Event(Box::new(row)))).await.is_err() || finished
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

/// Follows sweep `id`: the receiver gets the sweep as it is, then the sweep again after
/// each change of its jobs (the changes that arrived together as one), and ends with the
/// snapshot in which every job has finished, or when dropped. A progress event moves a
/// job's step in memory; only the rarer events (a start, a screening, a re-test, the end)
/// re-read that one job, and falling behind a live channel re-reads the sweep.
pub async fn follow_sweep(
    store: Store,
    scheduler: &Scheduler,
    id: i64,
) -> Result<mpsc::Receiver<Result<SweepRow>>> {
    // The grid's jobs never change; subscribed to before the snapshot is read, so an event
    // stored after the read arrives live and one stored before is in the read.
    let mut live = StreamMap::new();
    for (_, job) in store.sweep(id).await?.jobs.iter().filter(|(_, j)| !j.state.is_finished()) {
        live.insert(job.id, BroadcastStream::new(scheduler.subscribe_job(job.id)));
    }
    let mut sweep = store.sweep(id).await?;
    let (tx, rx) = mpsc::channel(4);
    tokio::spawn(async move {
        loop {
            let finished = sweep.jobs.iter().all(|(_, j)| j.state.is_finished());
            if tx.send(Ok(sweep.clone())).await.is_err() || finished {
                return;
            }
            let first = tokio::select! {
                next = live.next() => match next {
                    Some(next) => next,
                    None => return,
                },
                () = tx.closed() => return,
            };
            let (mut reread, mut changed) = (false, HashSet::new());
            let mut note =
                |(job, received): (i64, Result<EventRow, BroadcastStreamRecvError>)| match received
                {
                    Ok(EventRow { body: Event::Progress { step, .. }, seq, .. }) => {
                        if let Some((_, j)) = sweep.jobs.iter_mut().find(|(_, j)| j.id == job) {
                            (j.step, j.last_seq) = (step, seq);
                        }
                    }
                    Ok(EventRow { body: Event::Checkpoint { .. }, seq, .. }) => {
                        if let Some((_, j)) = sweep.jobs.iter_mut().find(|(_, j)| j.id == job) {
                            j.last_seq = seq;
                        }
                    }
                    Ok(_) => drop(changed.insert(job)),
                    Err(BroadcastStreamRecvError::Lagged(_)) => reread = true,
                };
            note(first);
            while let Some(next) = ready(&mut live).await {
                note(next);
            }
            let fresh = if reread {
                store.sweep(id).await.map(|s| sweep = s)
            } else {
                refresh(&store, &mut sweep, &changed).await
            };
            if let Err(e) = fresh {
                return drop(tx.send(Err(e)).await);
            }
        }
    });
    Ok(rx)
}

/// Re-reads the jobs in `changed` into `sweep`.
async fn refresh(store: &Store, sweep: &mut SweepRow, changed: &HashSet<i64>) -> Result<()> {
    for (_, job) in sweep.jobs.iter_mut().filter(|(_, j)| changed.contains(&j.id)) {
        *job = store.job(job.id).await?;
    }
    Ok(())
}

/// The stream's next item if one is waiting now; `None` if it would have to wait (or ended).
async fn ready<S: Stream + Unpin>(stream: &mut S) -> Option<S::Item> {
    std::future::poll_fn(|cx| match Pin::new(&mut *stream).poll_next(cx) {
        Poll::Ready(item) => Poll::Ready(item),
        Poll::Pending => Poll::Ready(None),
    })
    .await
}
