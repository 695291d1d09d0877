//! The scheduler: a queue in the database, at most `max_concurrent` jobs training at once,
//! each on a blocking thread. Every event is written to the store before training goes on,
//! and the event hub hands each stored event to the streams that follow its job.
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::Notify;

use super::hub::EventHub;
use super::{Event, JobState};
use crate::demos::Trajectory;
use crate::error::{Error, Result};
use crate::learn::{parse_device, train};
use crate::sim::registry::CompiledEnv;
use crate::store::{EventRow, JobChange, JobRow, NewPolicy, Store};

#[derive(Debug, Clone)]
pub struct SchedulerConfig {
    /// Jobs training at once.
    pub max_concurrent: usize,
    /// Jobs waiting, at most (creating more is RESOURCE_EXHAUSTED).
    pub max_queued: usize,
    /// The data folder: checkpoints go to `jobs/<id>/` inside it.
    pub data_dir: PathBuf,
    /// robosuite's assets, for composing the scenes.
    pub assets: PathBuf,
    /// Process deaths while a job ran before it fails instead of resuming.
    pub max_crashes: u32,
}

/// Cheap to clone; one per server.
#[derive(Clone)]
pub struct Scheduler {
    inner: Arc<Inner>,
}

struct Inner {
    store: Store,
    config: SchedulerConfig,
    start_id: i64,
    wake: Notify,
    /// Cancel flags of the running jobs.
    running: Mutex<HashMap<i64, Arc<AtomicBool>>>,
    /// Set when the server stops: running jobs save their run and go back to the queue.
    stopping: AtomicBool,
    /// Every stored event, live, to the watchers of its job.
    hub: EventHub,
    idle: Notify,
    /// No job is claimed before this (after a save failed for lack of disk space).
    paused_until: Mutex<Option<Instant>>,
}

/// How long the scheduler waits after a job's save could not be written.
const STORAGE_PAUSE: Duration = Duration::from_secs(10);

impl std::fmt::Debug for Scheduler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scheduler").field("config", &self.inner.config).finish_non_exhaustive()
    }
}

impl Scheduler {
    /// Requeues the jobs a previous process left running, then starts scheduling.
    pub async fn start(store: Store, config: SchedulerConfig, start_id: i64) -> Result<Self> {
        let cancelled = Event::Finished {
            state: JobState::Cancelled,
            message: "cancelled (the server stopped before the job saw the request)".into(),
            policy_id: None,
        };
        let failed = |message: &str| Event::Finished {
            state: JobState::Failed,
            message: message.to_owned(),
            policy_id: None,
        };
        for (id, state) in
            store.requeue_interrupted_jobs(&cancelled, config.max_crashes, failed).await?
        {
            tracing::info!(
                job = id,
                state = state.as_str(),
                "job interrupted by the last shutdown"
            );
        }
        let inner = Arc::new(Inner {
            store,
            config,
            start_id,
            wake: Notify::new(),
            running: Mutex::new(HashMap::new()),
            stopping: AtomicBool::new(false),
            hub: EventHub::default(),
            idle: Notify::new(),
            paused_until: Mutex::new(None),
        });
        tokio::spawn(schedule(inner.clone()));
        inner.wake.notify_one();
        Ok(Self { inner })
    }

    pub fn config(&self) -> &SchedulerConfig {
        &self.inner.config
    }

    /// Looks at the queue now (after jobs were created).
    pub fn wake(&self) {
        self.inner.wake.notify_one();
    }

    /// Job `id`'s events stored from now on, as they are stored.
    pub fn subscribe_job(&self, id: i64) -> tokio::sync::broadcast::Receiver<EventRow> {
        self.inner.hub.subscribe(id)
    }

    /// Cancels job `id`: at once when queued, at its next update when running.
    pub async fn cancel(&self, id: i64) -> Result<JobRow> {
        let (state, cancelled) =
            self.inner.store.request_cancel(id, &Event::cancelled_while_queued()).await?;
        if let Some(event) = &cancelled {
            self.inner.hub.publish(event);
        }
        if state == JobState::Running
            && let Some(flag) = self.inner.running.lock().expect("running jobs").get(&id)
        {
            flag.store(true, Ordering::SeqCst);
        }
        self.inner.store.job(id).await
    }

    /// Stops scheduling; running jobs save their whole run and return to the queue, to
    /// resume at the next start. Waits up to `timeout` for them.
    pub async fn shutdown(&self, timeout: Duration) {
        self.inner.stopping.store(true, Ordering::SeqCst);
        self.inner.wake.notify_one();
        let deadline = Instant::now() + timeout;
        while !self.inner.running.lock().expect("running jobs").is_empty() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                tracing::warn!(
                    "jobs still running at shutdown; they resume from their last saved run"
                );
                return;
            }
            let _ = tokio::time::timeout(
                left.min(Duration::from_millis(200)),
                self.inner.idle.notified(),
            )
            .await;
        }
    }
}

async fn schedule(inner: Arc<Inner>) {
    loop {
        let _ = tokio::time::timeout(Duration::from_secs(2), inner.wake.notified()).await;
        if inner.stopping.load(Ordering::SeqCst) {
            return;
        }
        if inner.paused_until.lock().expect("pause").is_some_and(|until| Instant::now() < until) {
            continue;
        }
        while inner.running.lock().expect("running jobs").len() < inner.config.max_concurrent.max(1)
        {
            match inner.store.claim_next_job(inner.start_id).await {
                Ok(Some(job)) => {
                    let flag = Arc::new(AtomicBool::new(job.cancel_requested));
                    inner.running.lock().expect("running jobs").insert(job.id, flag.clone());
                    let inner = inner.clone();
                    tokio::spawn(async move {
                        let id = job.id;
                        run(&inner, job, flag).await;
                        inner.running.lock().expect("running jobs").remove(&id);
                        inner.wake.notify_one();
                        inner.idle.notify_waiters();
                    });
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::error!(error = %e, "claiming the next job");
                    break;
                }
            }
        }
    }
}

impl Inner {
    async fn record(&self, id: i64, event: &Event, change: &JobChange) {
        match self.store.append_job_event(id, event, change).await {
            Ok(stored) => self.hub.publish(&stored),
            Err(e) => tracing::error!(job = id, error = %e, "storing a job event"),
        }
    }

    async fn finish(&self, id: i64, state: JobState, message: String, policy: Option<NewPolicy>) {
        let body = |policy_id| Event::Finished { state, message: message.clone(), policy_id };
        match self.store.finish_job(id, state, &message, body, policy.as_ref()).await {
            Ok((policy_id, stored)) => {
                self.hub.publish(&stored);
                tracing::info!(job = id, state = state.as_str(), policy = policy_id, "job finished")
            }
            Err(e) => tracing::error!(job = id, error = %e, "storing the end of a job"),
        }
    }
}

/// Runs one claimed job to its end (or back to the queue when the server stops).
async fn run(inner: &Arc<Inner>, job: JobRow, cancel: Arc<AtomicBool>) {
    let id = job.id;
    let out = inner.config.data_dir.join("jobs").join(id.to_string());
    let prepared = prepare(inner, &job).await;
    let (config, demos) = match prepared {
        Ok(p) => p,
        Err(e) => return inner.finish(id, JobState::Failed, e.to_string(), None).await,
    };
    let device = match parse_device(&job.device) {
        Ok(device) => device,
        Err(e) => return inner.finish(id, JobState::Failed, e.to_string(), None).await,
    };
    let resumed_from_step = train::saved_run_step(&out).unwrap_or(0) as u64;
    // Each job gets its share of the cores, so that concurrent jobs do not oversubscribe
    // them (OpenMP threads spin-waiting on each other cut updates/s tenfold on this
    // project's 2-core machine); `train` sets libtorch's thread count (per thread) from it,
    // one fewer when the environment steps on its own thread.
    let threads = (std::thread::available_parallelism().map_or(1, |n| n.get())
        / inner.config.max_concurrent.max(1))
    .max(1);
    let (precision, overlap) = (config.resolved_precision(device), config.overlap);
    let started = Event::Started {
        attempt: job.attempts,
        resumed_from_step,
        precision: Some(precision),
        overlap,
        threads: config.update_threads(threads) as u32,
    };
    inner.record(id, &started, &JobChange::default()).await;
    tracing::info!(
        job = id,
        attempt = job.attempts,
        resumed_from_step,
        precision = precision.name(),
        overlap,
        "job started"
    );

    let handle = tokio::runtime::Handle::current();
    let (inner2, job2, out2, cancel2) = (inner.clone(), job.clone(), out.clone(), cancel.clone());
    let trained = tokio::task::spawn_blocking(move || {
        let compiled = CompiledEnv::build(&job2.env, job2.seed, &inner2.config.assets)?;
        std::fs::create_dir_all(&out2)
            .map_err(|e| Error::io(format_args!("creating {}", out2.display()), e))?;
        let started = Instant::now();
        let first = resumed_from_step;
        let mut best_screened = job2.best_success;
        let outcome = train::train(
            &compiled,
            &demos,
            &config,
            train::Compute { device, threads },
            &out2,
            true,
            |progress| {
                let keep_going =
                    || !(cancel2.load(Ordering::SeqCst) || inner2.stopping.load(Ordering::SeqCst));
                let (event, change) = match progress {
                    train::Progress::Update { step, metrics } => {
                        let step = *step as u64;
                        if step.is_multiple_of(job2.report_every.max(1)) || step == job2.updates {
                            let rate =
                                (step - first) as f64 / started.elapsed().as_secs_f64().max(1e-9);
                            let eta_s =
                                if rate > 0.0 { (job2.updates - step) as f64 / rate } else { 0.0 };
                            let event = Event::Progress {
                                step,
                                updates: job2.updates,
                                losses: *metrics,
                                updates_per_sec: rate,
                                eta_s,
                            };
                            handle.block_on(inner2.record(
                                id,
                                &event,
                                &JobChange { step: Some(step), ..JobChange::default() },
                            ));
                        }
                        return keep_going();
                    }
                    train::Progress::Testing => return keep_going(),
                    train::Progress::Screened { step, evaluation, kept } => {
                        // Until the re-test, the job's best is its best screening (by grasp, the
                        // rate the job reports).
                        let better =
                            best_screened.is_none_or(|b| evaluation.grasp_success_rate > b);
                        if better {
                            best_screened = Some(evaluation.grasp_success_rate);
                        }
                        let change = JobChange {
                            step: Some(*step as u64),
                            last_evaluation: Some(*evaluation),
                            best_success: better.then_some(evaluation.grasp_success_rate),
                            ..JobChange::default()
                        };
                        (
                            Event::Screened {
                                step: *step as u64,
                                evaluation: *evaluation,
                                kept: *kept,
                            },
                            change,
                        )
                    }
                    train::Progress::Tested(test) => {
                        let event = Event::Tested {
                            step: test.step as u64,
                            last: test.last,
                            evaluation: test.evaluation,
                            seeds: test.seeds.clone(),
                        };
                        // The last checkpoint's re-test is the job's newest evaluation.
                        let last_evaluation = test.last.then_some(test.evaluation);
                        handle.block_on(inner2.record(
                            id,
                            &event,
                            &JobChange { last_evaluation, ..JobChange::default() },
                        ));
                        return keep_going();
                    }
                    train::Progress::CheckpointSaved { step, best } => (
                        Event::Checkpoint {
                            step: *step as u64,
                            kind: if *best { "best" } else { "last" }.to_owned(),
                        },
                        JobChange::default(),
                    ),
                    train::Progress::RunSaved { step } => (
                        Event::Checkpoint { step: *step as u64, kind: "resume".to_owned() },
                        JobChange::default(),
                    ),
                };
                handle.block_on(inner2.record(id, &event, &change));
                true
            },
        )?;
        Ok::<_, Error>(outcome)
    })
    .await;

    let outcome = match trained {
        Ok(Ok(outcome)) => outcome,
        Ok(Err(Error::Storage(storage))) => {
            // Not the job's fault: it goes back to the queue (from its last whole save) and
            // the scheduler waits before it claims anything again.
            tracing::warn!(
                job = id,
                problem = storage.message(),
                "job returned to the queue: its save could not be written"
            );
            *inner.paused_until.lock().expect("pause") = Some(Instant::now() + STORAGE_PAUSE);
            // The database may refuse the write too while the disk is full or read-only:
            // keep trying, so that the job does not stay `running` with nothing running it.
            while let Err(e) = inner.store.requeue_job(id).await {
                if inner.stopping.load(Ordering::SeqCst) {
                    return;
                }
                tracing::warn!(job = id, error = %e, "returning a job to the queue; retrying in 1 s");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            return;
        }
        Ok(Err(e)) => {
            // Internal causes name server paths: they go to the log, not to the job.
            let message = match &e {
                Error::Internal(cause) => {
                    tracing::error!(job = id, error = format!("{cause:#}"), "job failed");
                    "failed: an internal error (details are in the server log)".to_owned()
                }
                // The data folder's and the assets' paths mean nothing to the caller.
                other => other
                    .to_string()
                    .replace(&inner.config.data_dir.display().to_string(), "<data folder>")
                    .replace(&inner.config.assets.display().to_string(), "<assets>"),
            };
            return inner.finish(id, JobState::Failed, message, None).await;
        }
        Err(panic) => {
            return inner
                .finish(
                    id,
                    JobState::Failed,
                    format!("training stopped unexpectedly: {panic}"),
                    None,
                )
                .await;
        }
    };
    if outcome.cancelled && !cancel.load(Ordering::SeqCst) {
        // The server is stopping: the run is saved; the job resumes at the next start.
        if let Err(e) = inner.store.requeue_job(id).await {
            tracing::error!(job = id, error = %e, "returning a job to the queue");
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
        if let Err(e) = inner.store.update_job(id, &change).await {
            tracing::error!(job = id, error = %e, "storing the job's best checkpoint");
        }
    }
    let state = if outcome.cancelled { JobState::Cancelled } else { JobState::Succeeded };
    let name = if job.name.is_empty() { format!("job-{}", job.id) } else { job.name.clone() };
    match crate::serving::policy_of(name, &outcome.checkpoints, &inner.config.data_dir) {
        Ok(policy) => inner.finish(id, state, String::new(), Some(policy)).await,
        Err(e) => {
            inner.finish(id, JobState::Failed, format!("registering the policy: {e}"), None).await
        }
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
