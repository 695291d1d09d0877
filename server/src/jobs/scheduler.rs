//! The scheduler: a queue in the database, at most `max_concurrent` jobs training at once,
//! each on a blocking thread. Every event is written to the store before training goes on,
//! and the event hub hands each stored event to the streams that follow its job.
//!
//! Jobs are claimed under a lease: the worker's name and the claim's attempt, renewed every
//! `heartbeat` for `lease`. Many workers (processes, machines) may share one PostgreSQL
//! database and artifact folder: each claims different jobs (`FOR UPDATE SKIP LOCKED`), a job
//! whose worker died is taken over once its lease runs out and resumes from its last saved
//! run, and a worker that lost its lease finds every further write refused and stops the
//! job. The heartbeat also carries cancel and hold requests to the worker that runs the job.
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::Notify;

use super::hub::EventHub;
use super::pace::Pace;
use super::{Event, JobState};
use crate::artifacts::{Artifacts, Published};
use crate::demos::Trajectory;
use crate::error::{Error, Result};
use crate::learn::{parse_device, train};
use crate::sim::registry::CompiledEnv;
use crate::store::{EventRow, Interrupted, JobChange, JobRow, Lease, NewPolicy, Renewed, Store};

#[derive(Debug, Clone)]
pub struct SchedulerConfig {
    /// Jobs training at once.
    pub max_concurrent: usize,
    /// Jobs waiting, at most (creating more is RESOURCE_EXHAUSTED).
    pub max_queued: usize,
    /// The artifact store every worker reaches: checkpoints and saved runs go to
    /// `jobs/<id>/` in it (the data folder, unless `--artifacts` names another folder or a
    /// bucket).
    pub artifacts: Artifacts,
    /// robosuite's assets, for composing the scenes.
    pub assets: PathBuf,
    /// Process deaths while a job ran before it fails instead of resuming.
    pub max_crashes: u32,
    /// This worker's name (stored with the jobs it claims).
    pub worker: String,
    /// How long a claim holds without renewal.
    pub lease: Duration,
    /// How often the leases are renewed (and cancel and hold requests picked up).
    pub heartbeat: Duration,
    /// Threads each job trains with; None: the cores over `max_concurrent`.
    pub job_threads: Option<usize>,
    /// Take over running jobs whose lease ran out (other processes share the database);
    /// off for a SQLite file, which one process holds.
    pub takeover: bool,
}

/// A claimed job's lease and its flags: cancel and hold (asked by a caller), lost (another
/// worker took the job over).
struct Claim {
    lease: Lease,
    cancel: AtomicBool,
    hold: AtomicBool,
    lost: AtomicBool,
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
    /// The running jobs' claims.
    running: Mutex<HashMap<i64, Arc<Claim>>>,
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
        // A SQLite file has one process (its folder lock): every running job was its. On a
        // shared database, only the jobs this worker's name held; others' wait for their
        // leases to run out.
        let which =
            if config.takeover { Interrupted::OfWorker(&config.worker) } else { Interrupted::All };
        for (id, state) in
            store.requeue_interrupted_jobs(which, &cancelled, config.max_crashes, failed).await?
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
        tokio::spawn(heartbeat(inner.clone()));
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

    /// On a shared PostgreSQL database: hands the watchers in this process the events other
    /// processes store (workers), as their transactions commit, and looks at the queue as
    /// soon as any process queues jobs; no polling for either. After a lost connection it
    /// catches every watched job up from the store. Nothing on SQLite.
    pub async fn follow_other_processes(&self) -> Result<()> {
        if let Some(notifications) = self.inner.store.notifications().await? {
            tokio::spawn(relay(self.inner.clone(), notifications));
        }
        Ok(())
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
        // Running here: at its next update; on another worker: at that worker's next
        // heartbeat, which reads the flag.
        if state == JobState::Running
            && let Some(claim) = self.inner.running.lock().expect("running jobs").get(&id)
        {
            claim.cancel.store(true, Ordering::SeqCst);
        }
        self.inner.store.job(id).await
    }

    /// Puts job `id` on hold: at once when queued; when running, at its next update, with
    /// its run saved, back to the queue on hold.
    pub async fn hold(&self, id: i64) -> Result<JobRow> {
        let (state, held) = self.inner.store.request_hold(id).await?;
        if let Some(event) = &held {
            self.inner.hub.publish(event);
        }
        if state == JobState::Running {
            self.set_hold(id, true);
        }
        self.inner.store.job(id).await
    }

    /// Releases held job `id`: back in the queue, it resumes from its saved run.
    pub async fn release(&self, id: i64) -> Result<JobRow> {
        let (state, released) = self.inner.store.release_job(id).await?;
        if let Some(event) = &released {
            self.inner.hub.publish(event);
        }
        if state == JobState::Running {
            self.set_hold(id, false);
        }
        self.inner.wake.notify_one();
        self.inner.store.job(id).await
    }

    /// Tells job `id`, where it runs here, to stop (or not) at its next update; on another
    /// worker, that worker's next heartbeat reads the flag.
    fn set_hold(&self, id: i64, hold: bool) {
        if let Some(claim) = self.inner.running.lock().expect("running jobs").get(&id) {
            claim.hold.store(hold, Ordering::SeqCst);
        }
    }

    /// Stops scheduling at once: no job is claimed from now on, and each running job
    /// takes no update after its current one but saves its whole run and returns to the
    /// queue. Does not wait ([`Self::shutdown`] does).
    pub fn stop_now(&self) {
        self.inner.stopping.store(true, Ordering::SeqCst);
        self.inner.wake.notify_one();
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
        if inner.config.takeover {
            take_back_expired(&inner).await;
        }
        while inner.running.lock().expect("running jobs").len() < inner.config.max_concurrent {
            let lease_s = inner.config.lease.as_secs_f64();
            match inner.store.claim_next_job(inner.start_id, &inner.config.worker, lease_s).await {
                Ok(Some(job)) => {
                    let claim = Arc::new(Claim {
                        lease: Lease::of(&job, &inner.config.worker),
                        cancel: AtomicBool::new(job.cancel_requested),
                        hold: AtomicBool::new(false),
                        lost: AtomicBool::new(false),
                    });
                    inner.running.lock().expect("running jobs").insert(job.id, claim.clone());
                    let inner = inner.clone();
                    tokio::spawn(async move {
                        let id = job.id;
                        run(&inner, job, &claim).await;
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

async fn relay(inner: Arc<Inner>, mut notifications: crate::store::jobs::Notifications) {
    use crate::store::jobs::Notice;
    loop {
        if inner.stopping.load(Ordering::SeqCst) {
            return;
        }
        let catch_up: Vec<(i64, i64)> = match notifications.next().await {
            // Only jobs someone here watches, and only events not yet handed out (this
            // process's own scheduler publishes its events before their notification comes).
            Ok(Notice::Event(job, seq)) => match inner.hub.newest(job) {
                Some(newest) if seq > newest => {
                    vec![(job, if newest > 0 { newest } else { seq - 1 })]
                }
                _ => vec![],
            },
            Ok(Notice::Queued) => {
                inner.wake.notify_one();
                vec![]
            }
            Ok(Notice::Lost) => {
                tracing::warn!("lost the database's notifications; catching the watched jobs up");
                inner.wake.notify_one();
                inner.hub.watched().into_iter().filter(|(_, newest)| *newest > 0).collect()
            }
            Err(e) => {
                tracing::warn!(error = %e, "receiving notifications; retrying in 1 s");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        for (job, after) in catch_up {
            match inner.store.job_events(job, after, super::hub::LIVE_EVENTS as u32).await {
                Ok(events) => events.iter().for_each(|e| inner.hub.publish(e)),
                Err(e) => tracing::warn!(job, error = %e, "reading a notified job event"),
            }
        }
    }
}

/// Running jobs whose lease ran out (their worker died or lost the database) go back to the
/// queue, or end where a cancel was asked or they crashed too often.
async fn take_back_expired(inner: &Inner) {
    let cancelled = Event::Finished {
        state: JobState::Cancelled,
        message: "cancelled (its worker stopped before the job saw the request)".into(),
        policy_id: None,
    };
    let failed = |message: &str| Event::Finished {
        state: JobState::Failed,
        message: message.to_owned(),
        policy_id: None,
    };
    match inner
        .store
        .requeue_interrupted_jobs(
            Interrupted::Expired,
            &cancelled,
            inner.config.max_crashes,
            failed,
        )
        .await
    {
        Ok(jobs) => {
            for (id, state) in jobs {
                tracing::warn!(
                    job = id,
                    state = state.as_str(),
                    "a job's lease ran out: its worker is gone"
                );
            }
        }
        Err(e) => tracing::error!(error = %e, "taking back jobs whose lease ran out"),
    }
}

/// Renews this worker's leases every `heartbeat`; a job missing from the renewed ones was
/// taken over (it stops without writing), a job flagged in the database is cancelled or
/// held.
async fn heartbeat(inner: Arc<Inner>) {
    loop {
        tokio::time::sleep(inner.config.heartbeat).await;
        if inner.stopping.load(Ordering::SeqCst)
            && inner.running.lock().expect("running jobs").is_empty()
        {
            return;
        }
        // Only jobs claimed before the renewal are judged by it.
        let before: Vec<i64> =
            inner.running.lock().expect("running jobs").keys().copied().collect();
        if before.is_empty() {
            continue;
        }
        let renewed =
            inner.store.renew_leases(&inner.config.worker, inner.config.lease.as_secs_f64()).await;
        let renewed: HashMap<i64, Renewed> = match renewed {
            Ok(rows) => rows.into_iter().map(|r| (r.id, r)).collect(),
            Err(e) => {
                // The lease runs on; the next beat tries again.
                tracing::warn!(error = %e, "renewing the job leases");
                continue;
            }
        };
        let running = inner.running.lock().expect("running jobs");
        for (id, claim) in before.iter().filter_map(|id| Some((id, running.get(id)?))) {
            match renewed.get(id) {
                Some(r) => {
                    if r.cancel_requested {
                        claim.cancel.store(true, Ordering::SeqCst);
                    }
                    claim.hold.store(r.held, Ordering::SeqCst);
                }
                None => {
                    if !claim.lost.swap(true, Ordering::SeqCst) {
                        tracing::warn!(
                            job = id,
                            "this worker lost the job's lease: another worker took it over; stopping it"
                        );
                    }
                }
            }
        }
    }
}

impl Inner {
    async fn record(&self, claim: &Claim, event: &Event, change: &JobChange) {
        match self.store.append_job_event(&claim.lease, event, change).await {
            Ok(stored) => self.hub.publish(&stored),
            Err(Error::LeaseLost(id)) => {
                tracing::warn!(job = id, "the job's lease passed to another worker; stopping it");
                claim.lost.store(true, Ordering::SeqCst);
            }
            Err(e) => tracing::error!(job = claim.lease.job_id, error = %e, "storing a job event"),
        }
    }

    async fn finish(
        &self,
        claim: &Claim,
        state: JobState,
        message: String,
        policy: Option<NewPolicy>,
    ) -> bool {
        let id = claim.lease.job_id;
        let body = |policy_id| Event::Finished { state, message: message.clone(), policy_id };
        match self.store.finish_job(&claim.lease, state, &message, body, policy.as_ref()).await {
            Ok((policy_id, stored)) => {
                self.hub.publish(&stored);
                tracing::info!(
                    job = id,
                    state = state.as_str(),
                    policy = policy_id,
                    "job finished"
                );
                true
            }
            Err(Error::LeaseLost(_)) => {
                tracing::warn!(
                    job = id,
                    "the job's lease passed to another worker before it ended here"
                );
                false
            }
            Err(e) => {
                tracing::error!(job = id, error = %e, "storing the end of a job");
                false
            }
        }
    }

    /// A job that met `e` before its end: back to the queue (from its last whole save) for
    /// a storage problem, which is not the job's fault (the scheduler then waits before it
    /// claims anything again); failed for anything else.
    async fn back_to_queue_or_fail(&self, claim: &Claim, e: Error) {
        let id = claim.lease.job_id;
        if let Error::Storage(storage) = e {
            tracing::warn!(
                job = id,
                problem = storage.message(),
                "job returned to the queue: its save could not be written"
            );
            *self.paused_until.lock().expect("pause") = Some(Instant::now() + STORAGE_PAUSE);
            // The database may refuse the write too while the disk is full or read-only:
            // keep trying, so that the job does not stay `running` with nothing running it.
            while let Err(e) = self.store.requeue_job(&claim.lease, None).await {
                if self.stopping.load(Ordering::SeqCst) {
                    return;
                }
                tracing::warn!(job = id, error = %e, "returning a job to the queue; retrying in 1 s");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            return;
        }
        // Internal causes name server paths: they go to the log, not to the job.
        let message = match &e {
            Error::Internal(cause) => {
                tracing::error!(job = id, error = format!("{cause:#}"), "job failed");
                "failed: an internal error (details are in the server log)".to_owned()
            }
            // The artifact folder's and the assets' paths mean nothing to the caller.
            other => other
                .to_string()
                .replace(&self.config.artifacts.root().display().to_string(), "<artifacts>")
                .replace(&self.config.assets.display().to_string(), "<assets>"),
        };
        self.finish(claim, JobState::Failed, message, None).await;
    }
}

/// Runs one claimed job to its end (or back to the queue when the server stops).
async fn run(inner: &Arc<Inner>, job: JobRow, claim: &Arc<Claim>) {
    let id = job.id;
    let artifacts = inner.config.artifacts.clone();
    let out = artifacts.job_dir(id);
    // This worker holds the job now, so nobody else is writing its saves: with a bucket, the
    // local folder becomes the bucket's copy; a save the job's last worker left half-written
    // (it died mid-save; the whole save before it stays) goes.
    let out2 = out.clone();
    let fetched = crate::serving::off_executor(move || {
        let published = artifacts.fetch_job(id)?;
        train::remove_partial_saves_of(&out2);
        Ok(published)
    })
    .await;
    let published = match fetched {
        Ok(published) => Arc::new(Mutex::new(published)),
        Err(e) => return inner.back_to_queue_or_fail(claim, e).await,
    };
    let prepared = prepare(inner, &job).await;
    let (config, demos) = match prepared {
        Ok(p) => p,
        Err(e) => {
            inner.finish(claim, JobState::Failed, e.to_string(), None).await;
            return;
        }
    };
    let device = match parse_device(&job.device) {
        Ok(device) => device,
        Err(e) => {
            inner.finish(claim, JobState::Failed, e.to_string(), None).await;
            return;
        }
    };
    let resumed_from_step = train::saved_run_step(&out).unwrap_or(0) as u64;
    // Each job gets its share of the cores, so that concurrent jobs do not oversubscribe
    // them (OpenMP threads spin-waiting on each other cut updates/s tenfold on this
    // project's 2-core machine); `train` sets libtorch's thread count (per thread) from it,
    // one fewer when the environment steps on its own thread.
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

    let handle = tokio::runtime::Handle::current();
    let (inner2, job2, out2, claim2) = (inner.clone(), job.clone(), out.clone(), claim.clone());
    let published2 = published.clone();
    let trained = tokio::task::spawn_blocking(move || {
        let compiled = CompiledEnv::build(&job2.env, job2.seed, &inner2.config.assets)?;
        std::fs::create_dir_all(&out2)
            .map_err(|e| Error::io(format_args!("creating {}", out2.display()), e))?;
        let started = Instant::now();
        let first = resumed_from_step;
        let mut best_screened = job2.best_success;
        let outcome = train::train(
            train::Run {
                compiled: &compiled,
                demos: &demos,
                config: &config,
                compute: train::Compute { device, threads },
                out: &out2,
                resume: true,
            },
            |progress| {
                let keep_going = || {
                    !(claim2.cancel.load(Ordering::SeqCst)
                        || claim2.hold.load(Ordering::SeqCst)
                        || claim2.lost.load(Ordering::SeqCst)
                        || inner2.stopping.load(Ordering::SeqCst))
                };
                let (event, change) = match progress {
                    train::Progress::Update { step, metrics } => {
                        let step = *step as u64;
                        if step.is_multiple_of(job2.report_every.max(1)) || step == job2.updates {
                            let rate =
                                (step - first) as f64 / started.elapsed().as_secs_f64().max(1e-9);
                            let pace = Pace::of_attempt(job2.updates.saturating_sub(step), rate);
                            let eta_s = pace.eta_s().unwrap_or(0.0);
                            let event = Event::Progress {
                                step,
                                updates: job2.updates,
                                losses: *metrics,
                                updates_per_sec: rate,
                                eta_s,
                            };
                            handle.block_on(inner2.record(
                                &claim2,
                                &event,
                                &JobChange {
                                    step: Some(step),
                                    updates_per_sec: Some(rate),
                                    ..JobChange::default()
                                },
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
                    train::Progress::StoppedEarly { step, best_step } => (
                        Event::StoppedEarly {
                            step: *step as u64,
                            best_step: *best_step as u64,
                            patience: config.patience as u64,
                        },
                        JobChange { stopped_early_at: Some(*step as u64), ..JobChange::default() },
                    ),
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
                            &claim2,
                            &event,
                            &JobChange { last_evaluation, ..JobChange::default() },
                        ));
                        return keep_going();
                    }
                    // `last` and `best` reach the bucket once, before the policy registers.
                    train::Progress::CheckpointSaved { step, best } => (
                        Event::Checkpoint {
                            step: *step as u64,
                            kind: if *best { "best" } else { "last" }.to_owned(),
                        },
                        JobChange::default(),
                    ),
                    train::Progress::RunSaved { step } => {
                        publish(&inner2, &claim2, &published2);
                        (
                            Event::Checkpoint { step: *step as u64, kind: "resume".to_owned() },
                            JobChange::default(),
                        )
                    }
                };
                handle.block_on(inner2.record(&claim2, &event, &change));
                true
            },
        )?;
        Ok::<_, Error>(outcome)
    })
    .await;

    let outcome = match trained {
        Ok(Ok(outcome)) => outcome,
        Ok(Err(e)) => return inner.back_to_queue_or_fail(claim, e).await,
        Err(panic) => {
            let message = format!("training stopped unexpectedly: {panic}");
            inner.finish(claim, JobState::Failed, message, None).await;
            return;
        }
    };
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
    let sent =
        crate::serving::off_executor(move || publish_or_fail(&inner2, &claim2, &published2)).await;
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
