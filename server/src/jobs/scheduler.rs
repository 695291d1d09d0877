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
use super::{Event, JobState};
use crate::artifacts::Artifacts;
use crate::error::{Error, Result};
use crate::store::{EventRow, Interrupted, JobChange, JobRow, Lease, NewPolicy, Renewed, Store};

mod runner;

use runner::run;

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
    /// Where each heartbeat writes this process's health ([`super::health`]); None: nowhere.
    pub health_file: Option<PathBuf>,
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
    /// When the database last answered a claim or a renewal, ms since the epoch.
    database_ok_ms: std::sync::atomic::AtomicU64,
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
            metrics::counter!(crate::telemetry::JOB_CRASHES).increment(1);
        }
        let inner = Arc::new(Inner {
            store,
            config,
            start_id,
            wake: Notify::new(),
            running: Mutex::new(HashMap::new()),
            stopping: AtomicBool::new(false),
            database_ok_ms: std::sync::atomic::AtomicU64::new(0),
            hub: EventHub::default(),
            idle: Notify::new(),
            paused_until: Mutex::new(None),
        });
        tokio::spawn(schedule(inner.clone()));
        tokio::spawn(heartbeat(inner.clone()));
        inner.wake.notify_one();
        Ok(Self { inner })
    }

    /// Jobs this process runs now (the leases it holds).
    pub fn running_count(&self) -> usize {
        self.inner.running.lock().expect("running jobs").len()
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
        metrics::counter!(crate::telemetry::JOB_HOLDS).increment(1);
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
            let claimed =
                inner.store.claim_next_job(inner.start_id, &inner.config.worker, lease_s).await;
            if claimed.is_ok() {
                inner.database_answered();
            }
            match claimed {
                Ok(Some(job)) => {
                    metrics::counter!(crate::telemetry::WORKER_CLAIMS).increment(1);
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
                metrics::counter!(crate::telemetry::WORKER_TAKEOVERS).increment(1);
                metrics::counter!(crate::telemetry::JOB_CRASHES).increment(1);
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
        inner.write_health();
        // Only jobs claimed before the renewal are judged by it.
        let before: Vec<i64> =
            inner.running.lock().expect("running jobs").keys().copied().collect();
        if before.is_empty() {
            continue;
        }
        let renewed =
            inner.store.renew_leases(&inner.config.worker, inner.config.lease.as_secs_f64()).await;
        let renewed: HashMap<i64, Renewed> = match renewed {
            Ok(rows) => {
                inner.database_answered();
                metrics::counter!(crate::telemetry::WORKER_RENEWALS).increment(rows.len() as u64);
                rows.into_iter().map(|r| (r.id, r)).collect()
            }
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
                        metrics::counter!(crate::telemetry::WORKER_LEASES_LOST).increment(1);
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
    fn database_answered(&self) {
        self.database_ok_ms.store(super::health::now_unix_ms(), Ordering::Relaxed);
    }

    /// This beat's health, to `--health-file` where set.
    fn write_health(&self) {
        let Some(path) = &self.config.health_file else { return };
        let beat = super::health::Beat {
            worker: self.config.worker.clone(),
            at_unix_ms: super::health::now_unix_ms(),
            database_ok_unix_ms: self.database_ok_ms.load(Ordering::Relaxed),
            leases: self.running.lock().expect("running jobs").len(),
            heartbeat_seconds: self.config.heartbeat.as_secs_f64(),
            lease_seconds: self.config.lease.as_secs_f64(),
        };
        if let Err(e) = super::health::write(path, &beat) {
            tracing::warn!(path = %path.display(), error = %e, "writing the health file");
        }
    }

    async fn record(&self, claim: &Claim, event: &Event, change: &JobChange) {
        match self.store.append_job_event(&claim.lease, event, change).await {
            Ok(stored) => self.hub.publish(&stored),
            Err(Error::LeaseLost(id)) => {
                tracing::warn!(job = id, "the job's lease passed to another worker; stopping it");
                if !claim.lost.swap(true, Ordering::SeqCst) {
                    metrics::counter!(crate::telemetry::WORKER_LEASES_LOST).increment(1);
                }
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
                metrics::counter!(crate::telemetry::JOBS_FINISHED, "state" => state.as_str())
                    .increment(1);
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
