//! One claimed job's attempt, from fetching its folder to registering its policy: the
//! runner that stores each report of the run ([`super::super::progress`]) as it comes.
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use super::super::progress::ProgressMap;
use super::super::{Event, JobState};
use super::{Claim, Inner};
use crate::artifacts::Published;
use crate::demos::Trajectory;
use crate::error::{Error, Result};
use crate::learn::{parse_device, train};
use crate::sim::registry::CompiledEnv;
use crate::store::{JobChange, JobRow};
use crate::telemetry::traces;
use tracing::Instrument as _;

/// Runs one claimed job to its end (or back to the queue when the server stops), in the
/// attempt's span (traces on), which continues the trace of the call that created the job.
pub(super) async fn run(inner: &Arc<Inner>, job: JobRow, claim: &Arc<Claim>) {
    let worker = &inner.config.worker;
    let span = traces::attempt_span(job.id, job.attempts, worker, job.trace_parent.as_deref());
    attempt(inner, job, claim).instrument(span).await;
}

async fn attempt(inner: &Arc<Inner>, job: JobRow, claim: &Arc<Claim>) {
    let Some(attempt) = Attempt::prepare(inner, &job, claim).await else { return };
    let published = attempt.published.clone();
    let trained = attempt.train(inner, &job, claim).await;
    let outcome = match trained {
        Ok(Ok(outcome)) => outcome,
        Ok(Err(e)) => return inner.back_to_queue_or_fail(claim, e).await,
        Err(panic) => {
            let message = format!("training stopped unexpectedly: {panic}");
            inner.finish(claim, JobState::Failed, message, None).await;
            return;
        }
    };
    conclude(inner, &job, claim, outcome, published).await;
}

/// One attempt at a claimed job, ready to train: its folder fetched, its settings and
/// demonstrations read, its share of the cores decided and its start recorded.
struct Attempt {
    out: PathBuf,
    published: Arc<Mutex<Published>>,
    config: train::TrainConfig,
    demos: Vec<Trajectory>,
    device: tch::Device,
    threads: usize,
    resumed_from_step: u64,
}

impl Attempt {
    /// None when the job could not start (it has been returned to the queue or failed).
    async fn prepare(inner: &Arc<Inner>, job: &JobRow, claim: &Arc<Claim>) -> Option<Self> {
        let id = job.id;
        let artifacts = inner.config.artifacts.clone();
        let out = artifacts.job_dir(id);
        // This worker holds the job now, so nobody else is writing its saves: with a bucket,
        // the local folder becomes the bucket's copy; a save the job's last worker left
        // half-written (it died mid-save; the whole save before it stays) goes.
        let out2 = out.clone();
        let fetched = crate::serving::off_executor(move || {
            let published = artifacts.fetch_job(id)?;
            train::remove_partial_saves_of(&out2);
            Ok(published)
        })
        .instrument(traces::phase("fetch"))
        .await;
        let published = match fetched {
            Ok(published) => Arc::new(Mutex::new(published)),
            Err(e) => {
                inner.back_to_queue_or_fail(claim, e).await;
                return None;
            }
        };
        let ready =
            async { Ok::<_, Error>((prepare(inner, job).await?, parse_device(&job.device)?)) };
        let ((config, demos), device) = match ready.await {
            Ok(ready) => ready,
            Err(e) => {
                inner.finish(claim, JobState::Failed, e.to_string(), None).await;
                return None;
            }
        };
        let resumed_from_step = train::saved_run_step(&out).unwrap_or(0) as u64;
        // Each job gets its share of the cores, so that concurrent jobs do not oversubscribe
        // them (OpenMP threads spin-waiting on each other cut updates/s tenfold on 2 cores);
        // `train` sets libtorch's thread count (per thread) from it, one fewer when the
        // environment steps on its own thread.
        let threads = inner.config.job_threads.unwrap_or_else(|| {
            (std::thread::available_parallelism().map_or(1, |n| n.get())
                / inner.config.max_concurrent.max(1))
            .max(1)
        });
        let (precision, overlap) = (config.resolved_precision(device), config.overlap);
        let started = Event::Started {
            worker: Some(inner.config.worker.clone()),
            attempt: job.attempts,
            resumed_from_step,
            precision: Some(precision),
            overlap,
            threads: config.update_threads(threads) as u32,
        };
        inner.record(claim, &started, &JobChange::default()).await;
        tracing::info!(
            job = id,
            attempt = job.attempts,
            resumed_from_step,
            worker = %inner.config.worker,
            precision = precision.name(),
            overlap,
            "job started"
        );
        Some(Self { out, published, config, demos, device, threads, resumed_from_step })
    }

    /// Trains on a thread of its own (`train`, at the background priority), each report of
    /// the run stored as its event ([`ProgressMap`]) before the run goes on.
    async fn train(
        self,
        inner: &Arc<Inner>,
        job: &JobRow,
        claim: &Arc<Claim>,
    ) -> std::result::Result<Result<train::TrainOutcome>, String> {
        let handle = tokio::runtime::Handle::current();
        let (inner, job, claim) = (inner.clone(), job.clone(), claim.clone());
        let span = tracing::Span::current();
        let (updates, screenings, retests) = (
            metrics::counter!(crate::telemetry::JOB_UPDATES),
            metrics::counter!(crate::telemetry::JOB_SCREENINGS),
            metrics::counter!(crate::telemetry::JOB_RETESTS),
        );
        // At the background priority: where the API serves from the same process (`serve`'s
        // embedded worker), robots' Act and Control calls come first; alone on a worker's
        // machine, training has the cores all the same.
        crate::serving::on_background_thread("train", move || {
            // The attempt's span goes on over the training thread's phases.
            let _attempt = span.enter();
            let compiled = CompiledEnv::build(&job.env, job.seed, &inner.config.assets)?;
            std::fs::create_dir_all(&self.out)
                .map_err(|e| Error::io(format_args!("creating {}", self.out.display()), e))?;
            let started = Instant::now();
            let mut map = ProgressMap {
                updates: job.updates,
                report_every: job.report_every,
                first: self.resumed_from_step,
                patience: self.config.patience as u64,
                best_screened: job.best_success,
            };
            let keep_going = || {
                !(claim.cancel.load(Ordering::SeqCst)
                    || claim.hold.load(Ordering::SeqCst)
                    || claim.lost.load(Ordering::SeqCst)
                    || inner.stopping.load(Ordering::SeqCst))
            };
            train::train(
                train::Run {
                    compiled: &compiled,
                    demos: &self.demos,
                    config: &self.config,
                    compute: train::Compute { device: self.device, threads: self.threads },
                    out: &self.out,
                    resume: true,
                },
                |progress| {
                    match progress {
                        train::Progress::Update { .. } => updates.increment(1),
                        train::Progress::Screened { .. } => screenings.increment(1),
                        train::Progress::Tested(_) => retests.increment(1),
                        _ => {}
                    }
                    let mapped = map.map(progress, started.elapsed().as_secs_f64());
                    if mapped.publish {
                        publish(&inner, &claim, &self.published);
                    }
                    if let Some((event, change)) = &mapped.record {
                        handle.block_on(inner.record(&claim, event, change));
                    }
                    !mapped.may_stop || keep_going()
                },
            )
        })
        .await
    }
}

/// After the run: back to the queue (held, or the server stopping), or the job's best and
/// its policy stored and the run's save dropped.
async fn conclude(
    inner: &Arc<Inner>,
    job: &JobRow,
    claim: &Arc<Claim>,
    outcome: train::TrainOutcome,
    published: Arc<Mutex<Published>>,
) {
    let id = job.id;
    if claim.lost.load(Ordering::SeqCst) {
        // Another worker holds the job now and resumes it from the last whole save.
        return;
    }
    if outcome.cancelled && !claim.cancel.load(Ordering::SeqCst) {
        // The server is stopping, or the job was put on hold: the run is saved; the job
        // resumes at the next start, or once released.
        let held = claim
            .hold
            .load(Ordering::SeqCst)
            .then_some(Event::Held { step: outcome.updates as u64 });
        match inner.store.requeue_job(&claim.lease, held.as_ref()).await {
            Ok(stored) => stored.iter().for_each(|event| inner.hub.publish(event)),
            Err(e) => tracing::error!(job = id, error = %e, "returning a job to the queue"),
        }
        return;
    }
    if let Some(step) = outcome.best_step {
        // The job's best is now the re-tested one (or the best screened, without a re-test).
        let tested = outcome.tests.iter().find(|t| t.step == step).map(|t| t.evaluation);
        let change = JobChange {
            best_success: outcome.best_grasp_success_rate,
            best_step: Some(step as u64),
            best_tested: tested,
            ..JobChange::default()
        };
        if let Err(e) = inner.store.update_job(&claim.lease, &change).await {
            tracing::error!(job = id, error = %e, "storing the job's best checkpoint");
        }
    }
    let state = if outcome.cancelled { JobState::Cancelled } else { JobState::Succeeded };
    let name = if job.name.is_empty() { format!("job-{}", job.id) } else { job.name.clone() };
    // The policy's files reach the artifact store before the policy is registered.
    let (inner2, claim2, published2) = (inner.clone(), claim.clone(), published.clone());
    let sent = crate::serving::off_executor(move || publish_or_fail(&inner2, &claim2, &published2))
        .instrument(traces::phase("publish"))
        .await;
    if let Err(e) = sent {
        return inner.back_to_queue_or_fail(claim, e).await;
    }
    let policy = match crate::serving::policy_of(
        name,
        &outcome.checkpoints,
        inner.config.artifacts.root(),
    ) {
        Ok(policy) => policy,
        Err(e) => {
            let message = format!("registering the policy: {e}");
            inner.finish(claim, JobState::Failed, message, None).await;
            return;
        }
    };
    if !inner.finish(claim, state, String::new(), Some(policy)).await {
        return;
    }
    // Ended and stored: nothing resumes the run again, so its save goes (a kill before this
    // leaves it behind, unread). The failed keep theirs, for a look at what they had.
    let artifacts = inner.config.artifacts.clone();
    let dropped = crate::serving::off_executor(move || {
        artifacts.drop_run_save(id, &mut published.lock().expect("published"))
    })
    .await;
    if let Err(e) = dropped {
        tracing::warn!(job = id, error = %e, "removing the ended job's run save");
    }
}

/// Publishes the job's saves to the artifact store (a bucket; nothing for a folder), unless
/// another worker holds the job now. Blocks.
fn publish_or_fail(inner: &Inner, claim: &Claim, published: &Mutex<Published>) -> Result<()> {
    if claim.lost.load(Ordering::SeqCst) {
        return Ok(());
    }
    let mut published = published.lock().expect("published");
    inner.config.artifacts.publish_job(claim.lease.job_id, &mut published)
}

/// The same during training: a save that could not be published stays local until the
/// next save publishes it (a worker that takes the job over meanwhile resumes from the
/// bucket's older save).
fn publish(inner: &Inner, claim: &Claim, published: &Mutex<Published>) {
    if let Err(e) = publish_or_fail(inner, claim, published) {
        tracing::warn!(job = claim.lease.job_id, error = %e, "publishing the job's save to the artifact store; the next save tries again");
    }
}

/// The job's settings and its demonstrations, concatenated in the job's dataset order.
async fn prepare(inner: &Inner, job: &JobRow) -> Result<(train::TrainConfig, Vec<Trajectory>)> {
    let config = job.config.clone();
    // Jobs stored by an older ciqld were not checked against today's bounds.
    config.validate().map_err(|e| {
        Error::FailedPrecondition(format!("the job's stored settings are out of range: {e}"))
    })?;
    let mut demos = Vec::new();
    for &dataset in &job.dataset_ids {
        demos.extend(inner.store.dataset_demos(dataset).await.map_err(|e| match e {
            Error::NotFound(what) => Error::FailedPrecondition(format!("{what} was deleted")),
            other => other,
        })?);
    }
    Ok((config, demos))
}
