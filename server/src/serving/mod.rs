//! Serving trained policies: checkpoints loaded once (their sha256 checked against the
//! store), cached, and run on a thread of their own per checkpoint, off the async executor.
//! Act calls that arrive while a forward pass runs are batched into the next one, so many
//! concurrent callers cost one forward pass each round instead of one each.
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};

use tokio::sync::oneshot;

use crate::artifacts::Artifacts;
use crate::error::{Error, Result};
use crate::learn::learner::Learner;
use crate::learn::{checkpoint, reward};
use crate::store::{CheckpointRow, NewPolicy, PolicyRow, Store};

/// Rows per forward pass, at most.
pub const MAX_BATCH_ROWS: usize = 1024;
/// Checkpoints kept loaded.
pub const CACHE_CAPACITY: usize = 16;
/// Act requests waiting for one checkpoint's thread, at most; past it a call is
/// RESOURCE_EXHAUSTED (retry) instead of queueing without bound behind a busy policy.
pub const MAX_QUEUED_REQUESTS: usize = 4096;

/// Runs blocking work (checkpoint loads, forward passes over many rows) on tokio's
/// blocking pool.
pub async fn off_executor<T: Send + 'static>(
    f: impl FnOnce() -> Result<T> + Send + 'static,
) -> Result<T> {
    tokio::task::spawn_blocking(f).await.map_err(|e| Error::Internal(e.into()))?
}

/// The nice value of background work (training, videos, evaluations), beside its scheduling
/// class [`SCHED_IDLE`](libc::SCHED_IDLE): Act and Control answer robots in real time, so
/// CPU-bound work takes only the cores they leave. Under the soak on 2 cores (4 minutes, the
/// same seed; both builds also gave the serving threads a 0.1 ms scheduler slice, since
/// dropped), Act's p99 outside faults was 11.1 ms with that work at nice 10 alone and 6.1 ms
/// in SCHED_IDLE: a woken inference or executor thread preempts an idle-class thread at once,
/// while a nice 10 thread may first finish its slice.
pub const BACKGROUND_NICE: libc::c_int = 10;

/// Moves the calling thread to the idle scheduling class at [`BACKGROUND_NICE`]; the threads
/// it starts afterwards (libtorch's, an evaluation's environment threads, Mesa's rendering
/// threads) inherit both. Call it only on a thread of the work's own: neither can be raised
/// back without privileges.
pub fn lower_this_threads_priority() {
    // SAFETY: gettid, getpriority, setpriority and sched_setscheduler on this thread's own id
    // (0 is the calling thread), with a parameter that lives across the call.
    let (class, nice) = unsafe {
        let tid = libc::gettid() as libc::id_t;
        let param = libc::sched_param { sched_priority: 0 };
        let class = libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
        // Never raised: a process already started at a lower priority keeps it.
        let nice = if libc::getpriority(libc::PRIO_PROCESS, tid) >= BACKGROUND_NICE {
            0
        } else {
            libc::setpriority(libc::PRIO_PROCESS, tid, BACKGROUND_NICE)
        };
        (class, nice)
    };
    if class != 0 || nice != 0 {
        tracing::debug!(error = %std::io::Error::last_os_error(), "lowering a background thread's priority");
    }
}

/// Runs `f` on a thread of its own named `name` at the background priority
/// ([`lower_this_threads_priority`]: a training attempt, an evaluation), off the executor;
/// its value, or what it panicked with.
pub async fn on_background_thread<T: Send + 'static>(
    name: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> std::result::Result<T, String> {
    let (tx, rx) = oneshot::channel();
    std::thread::Builder::new()
        .name(name.to_owned())
        .spawn(move || {
            lower_this_threads_priority();
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
            let _ = tx.send(outcome.map_err(|panic| {
                panic
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_owned())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "a panic".to_owned())
            }));
        })
        .map_err(|e| format!("starting the {name} thread: {e}"))?;
    rx.await.map_err(|_| format!("the {name} thread ended without an answer"))?
}

/// [`on_background_thread`] for work that returns this crate's errors; a panic is INTERNAL.
pub async fn in_background<T: Send + 'static>(
    name: &str,
    f: impl FnOnce() -> Result<T> + Send + 'static,
) -> Result<T> {
    on_background_thread(name, f)
        .await
        .map_err(|panic| Error::Internal(anyhow::anyhow!("the {name} thread panicked: {panic}")))?
}

struct Request {
    observations: Vec<f32>,
    rows: usize,
    sample: bool,
    reply: oneshot::Sender<Vec<f32>>,
    /// When it was sent to the inference thread.
    sent: std::time::Instant,
}

/// One loaded checkpoint and the thread that runs it.
pub struct Loaded {
    pub policy: PolicyRow,
    pub checkpoint: CheckpointRow,
    requests: mpsc::SyncSender<Request>,
}

impl Loaded {
    /// Actions for `rows` observations (row-major), the mean of the policy or a sample.
    pub async fn act(&self, observations: Vec<f32>, rows: usize, sample: bool) -> Result<Vec<f32>> {
        let (reply, answer) = oneshot::channel();
        let sent = std::time::Instant::now();
        self.requests.try_send(Request { observations, rows, sample, reply, sent }).map_err(
            |e| match e {
                mpsc::TrySendError::Full(_) => Error::ResourceExhausted(format!(
                    "policy {} has {MAX_QUEUED_REQUESTS} act requests waiting; retry shortly",
                    self.policy.id
                )),
                mpsc::TrySendError::Disconnected(_) => Error::Internal(anyhow::anyhow!(
                    "the inference thread of policy {} stopped",
                    self.policy.id
                )),
            },
        )?;
        let mut actions = answer.await.map_err(|_| {
            Error::Internal(anyhow::anyhow!(
                "the inference thread of policy {} dropped a request",
                self.policy.id
            ))
        })?;
        // The actor squashes with tanh, so a finite output is already in [-1, 1]; float32
        // rounding can leave it a hair outside, and a diverged network can give NaN. The
        // controller is never sent either.
        let width = actions.len() / rows.max(1);
        if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
            return Err(Error::FailedPrecondition(format!(
                "policy {} gave a non-finite action for observation {} of this call; its weights may have diverged, or the observation is far outside what it was trained on",
                self.policy.id,
                i / width.max(1)
            )));
        }
        for a in &mut actions {
            *a = a.clamp(-1.0, 1.0);
        }
        Ok(actions)
    }
}

/// The next request, waited for asleep; `None` once every sender is gone.
///
/// The thread never polls for it. A poll that yields between tries hands the core to whatever
/// else is runnable, the training and rendering threads of the idle class included, and a
/// thread that yielded is not woken when the request comes: it waits for the scheduler's next
/// tick (4 ms at HZ 250) to be run again. Under the soak (SQLite, 4 minutes, training beside
/// it), polling for 0.5 ms after each batch left 4.0% of requests waiting over 2.5 ms for this
/// thread; waiting asleep, which a request's arrival wakes at once, 1.0%.
fn next_request(requests: &mpsc::Receiver<Request>) -> Option<Request> {
    requests.recv().ok()
}

/// Runs requests in batches until every sender is gone.
fn infer(mut learner: Learner, requests: mpsc::Receiver<Request>) {
    // One libtorch thread here (the setting is per thread): at these sizes a forward pass
    // takes tens of microseconds, less than waking a second thread, and training jobs keep
    // the cores.
    tch::set_num_threads(1);
    let act_dim = learner.act_dim();
    use crate::telemetry as t;
    let (queue_seconds, compute_seconds) =
        (metrics::histogram!(t::ACT_QUEUE_SECONDS), metrics::histogram!(t::ACT_COMPUTE_SECONDS));
    let (batch_rows, batch_requests) =
        (metrics::histogram!(t::ACT_BATCH_ROWS), metrics::histogram!(t::ACT_BATCH_REQUESTS));
    while let Some(first) = next_request(&requests) {
        let mut rows = first.rows;
        let mut batch = vec![first];
        while rows < MAX_BATCH_ROWS {
            match requests.try_recv() {
                Ok(r) => {
                    rows += r.rows;
                    batch.push(r);
                }
                Err(_) => break,
            }
        }
        for sample in [false, true] {
            let group: Vec<Request> = batch.extract_if(.., |r| r.sample == sample).collect();
            if group.is_empty() {
                continue;
            }
            let computing = std::time::Instant::now();
            for r in &group {
                queue_seconds.record(computing.duration_since(r.sent).as_secs_f64());
            }
            batch_requests.record(group.len() as f64);
            batch_rows.record(group.iter().map(|r| r.rows).sum::<usize>() as f64);
            let observations: Vec<f32> = if group.len() == 1 {
                group[0].observations.clone()
            } else {
                group.iter().flat_map(|r| r.observations.iter().copied()).collect()
            };
            let actions = if sample {
                learner.act_sample(&observations)
            } else {
                learner.act_mean(&observations)
            };
            compute_seconds.record(computing.elapsed().as_secs_f64());
            let mut at = 0;
            for r in group {
                let n = r.rows * act_dim;
                let _ = r.reply.send(actions[at..at + n].to_vec());
                at += n;
            }
        }
    }
}

/// A checkpoint in the cache: (policy, kind).
type Key = (i64, String);
/// Loaded checkpoints, each with the tick of its last use.
type LoadedByKey = HashMap<Key, (u64, Arc<Loaded>)>;
/// The gate of each checkpoint being loaded.
type Gates = HashMap<Key, Arc<tokio::sync::Mutex<()>>>;

/// The loaded checkpoints, by (policy, kind).
pub struct PolicyCache {
    store: Store,
    artifacts: Artifacts,
    loaded: Mutex<(LoadedByKey, u64)>,
    /// One gate per checkpoint being loaded: concurrent first calls wait for one load.
    loading: Mutex<Gates>,
    loads: AtomicUsize,
    /// [`crate::telemetry::POLICY_CACHE_HITS`], its handle taken once.
    hits: metrics::Counter,
}

impl std::fmt::Debug for PolicyCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyCache").field("artifacts", &self.artifacts).finish_non_exhaustive()
    }
}

impl PolicyCache {
    pub fn new(store: Store, artifacts: Artifacts) -> Self {
        Self {
            store,
            artifacts,
            loaded: Mutex::new((HashMap::new(), 0)),
            loading: Mutex::new(HashMap::new()),
            loads: AtomicUsize::new(0),
            hits: metrics::counter!(crate::telemetry::POLICY_CACHE_HITS),
        }
    }

    /// Checkpoints loaded from disk so far (each load digests and reads the files).
    pub fn loads(&self) -> usize {
        self.loads.load(Ordering::Relaxed)
    }

    /// The policy and its checkpoint `kind` ("best", "last", or "" for best where there is
    /// one, else last).
    pub async fn checkpoint(
        &self,
        policy_id: i64,
        kind: &str,
    ) -> Result<(PolicyRow, CheckpointRow)> {
        let policy = self.store.policy(policy_id).await?;
        let pick = |k: &str| policy.checkpoints.iter().find(|c| c.kind == k).cloned();
        let checkpoint = match kind {
            "" => pick("best").or_else(|| pick("last")),
            "best" | "last" => pick(kind),
            other => {
                return Err(Error::invalid(
                    "checkpoint",
                    format!("{} is not best or last", crate::error::quote(other)),
                ));
            }
        }
        .ok_or_else(|| {
            Error::NotFound(format!(
                "checkpoint {} of policy {policy_id}",
                crate::error::quote(kind)
            ))
        })?;
        Ok((policy, checkpoint))
    }

    /// A fresh learner from a checkpoint (from the artifact store's bucket when the local
    /// copy is missing or stale), its files checked against the recorded sha256. Blocks:
    /// call it off the executor.
    pub fn load_learner(&self, policy: &PolicyRow, checkpoint: &CheckpointRow) -> Result<Learner> {
        Ok(checkpoint::load(&self.checked_out(policy, checkpoint)?, tch::Device::Cpu)?.0)
    }

    /// The local folder of a checkpoint (fetched from the bucket when missing or stale), its
    /// files checked against the recorded sha256. Blocks: call it off the executor.
    pub fn checked_out(&self, policy: &PolicyRow, checkpoint: &CheckpointRow) -> Result<PathBuf> {
        let current =
            |dir: &Path| checkpoint::digest(dir).is_ok_and(|(sha, _)| sha == checkpoint.sha256);
        let dir = self.artifacts.checkout(&checkpoint.path, current)?;
        let (sha, _) = checkpoint::digest(&dir)?;
        if sha != checkpoint.sha256 {
            return Err(Error::FailedPrecondition(format!(
                "checkpoint {} of policy {} does not match its recorded sha256 (its files changed on disk); refusing to load it",
                checkpoint.kind, policy.id
            )));
        }
        Ok(dir)
    }

    /// The rewards a checkpoint recovers for N transitions (row-major float32: observations
    /// and next observations N x obs, actions N x act; the caller checks the shapes). The
    /// forward passes run off the executor.
    pub async fn recover_transitions(
        self: &Arc<Self>,
        (policy, checkpoint): (PolicyRow, CheckpointRow),
        observations: Vec<f32>,
        actions: Vec<f32>,
        next_observations: Vec<f32>,
    ) -> Result<Vec<f64>> {
        let cache = self.clone();
        off_executor(move || {
            let learner = cache.load_learner(&policy, &checkpoint)?;
            Ok(reward::recover_transitions(&learner, &observations, &actions, &next_observations))
        })
        .await
    }

    /// Every stored trajectory of a dataset's recovered discounted return, and how it
    /// aligns with length. The dataset must come from the policy's environment.
    pub async fn dataset_alignment(
        self: &Arc<Self>,
        (policy, checkpoint): (PolicyRow, CheckpointRow),
        dataset_id: i64,
    ) -> Result<reward::Alignment> {
        let info = self.store.dataset(dataset_id).await?;
        if info.env != policy.env {
            return Err(Error::FailedPrecondition(format!(
                "dataset and env disagree: dataset {dataset_id} was recorded in {}, policy {} acts in {}",
                info.env, policy.id, policy.env
            )));
        }
        let demos = self.store.dataset_demos(dataset_id).await?;
        let cache = self.clone();
        off_executor(move || {
            Ok(reward::alignment(&cache.load_learner(&policy, &checkpoint)?, &demos))
        })
        .await
    }

    /// Names (policy, kind) held in the cache now.
    pub fn entries(&self) -> usize {
        self.loaded.lock().expect("policy cache").0.len()
    }

    /// The cached checkpoint under `key`, marked as just used.
    fn lookup(&self, key: &(i64, String)) -> Option<Arc<Loaded>> {
        let mut guard = self.loaded.lock().expect("policy cache");
        let (map, clock) = &mut *guard;
        *clock += 1;
        let now = *clock;
        map.get_mut(key).map(|(used, loaded)| {
            *used = now;
            loaded.clone()
        })
    }

    fn insert(&self, keys: &[(i64, String)], loaded: &Arc<Loaded>) {
        let mut guard = self.loaded.lock().expect("policy cache");
        let (map, clock) = &mut *guard;
        while map.len() + keys.len() > CACHE_CAPACITY {
            // Evict the least recently used; its thread ends with its last request.
            let Some(oldest) =
                map.iter().min_by_key(|(_, (used, _))| *used).map(|(k, _)| k.clone())
            else {
                break;
            };
            map.remove(&oldest);
            metrics::counter!(crate::telemetry::POLICY_CACHE_EVICTIONS).increment(1);
        }
        for key in keys {
            map.insert(key.clone(), (*clock, loaded.clone()));
        }
    }

    /// The loaded checkpoint, loading it on first use. A cache hit touches no database:
    /// policies and their checkpoints never change once registered.
    pub async fn get(self: &Arc<Self>, policy_id: i64, kind: &str) -> Result<Arc<Loaded>> {
        let asked = (policy_id, kind.to_owned());
        if let Some(hit) = self.lookup(&asked) {
            self.hits.increment(1);
            return Ok(hit);
        }
        let (policy, checkpoint) = self.checkpoint(policy_id, kind).await?;
        let resolved = (policy_id, checkpoint.kind.clone());
        // Single flight: the first caller loads, the others wait for it and find the hit
        // (as does a caller whose checkpoint was loaded under its other name).
        let gate = self
            .loading
            .lock()
            .expect("policy cache loads")
            .entry(resolved.clone())
            .or_default()
            .clone();
        let _turn = gate.lock().await;
        if let Some(hit) = self.lookup(&resolved) {
            self.insert(&[asked], &hit);
            return Ok(hit);
        }
        let loading = std::time::Instant::now();
        let loaded = self.load(policy, checkpoint).await;
        let result = if loaded.is_ok() { "ok" } else { "error" };
        metrics::counter!(crate::telemetry::POLICY_CACHE_LOADS, "result" => result).increment(1);
        crate::telemetry::observe_seconds(crate::telemetry::POLICY_LOAD_SECONDS, loading);
        self.loading.lock().expect("policy cache loads").remove(&resolved);
        let loaded = loaded?;
        let keys = if asked == resolved { vec![resolved] } else { vec![asked, resolved] };
        self.insert(&keys, &loaded);
        Ok(loaded)
    }

    /// Loads the checkpoint (off the executor) and starts its inference thread.
    async fn load(
        self: &Arc<Self>,
        policy: PolicyRow,
        checkpoint: CheckpointRow,
    ) -> Result<Arc<Loaded>> {
        self.loads.fetch_add(1, Ordering::Relaxed);
        let this = self.clone();
        let (p, c) = (policy.clone(), checkpoint.clone());
        let learner = tokio::task::spawn_blocking(move || this.load_learner(&p, &c))
            .await
            .map_err(|e| Error::Internal(e.into()))??;
        let (requests, receiver) = mpsc::sync_channel(MAX_QUEUED_REQUESTS);
        std::thread::Builder::new()
            .name(format!("policy-{}-{}", policy.id, checkpoint.kind))
            .spawn(move || infer(learner, receiver))
            .map_err(|e| Error::Internal(e.into()))?;
        Ok(Arc::new(Loaded { policy, checkpoint, requests }))
    }
}

/// The policy a set of checkpoints makes: `checkpoints` are (kind, checkpoint) pairs, each
/// recorded with its update, success and digest, its path relative to `data_dir` where it
/// lies inside. The algorithm and the env are the first checkpoint's.
pub fn policy_of(
    name: String,
    checkpoints: &[(&str, checkpoint::Saved)],
    data_dir: &Path,
) -> Result<NewPolicy> {
    let Some((_, first)) = checkpoints.first() else {
        return Err(Error::Internal(anyhow::anyhow!("policy {name:?}: no checkpoint")));
    };
    let rows = checkpoints
        .iter()
        .map(|(kind, c)| CheckpointRow {
            kind: (*kind).to_owned(),
            step: c.manifest.updates as u64,
            success_rate: c.manifest.success_rate,
            path: c.dir.strip_prefix(data_dir).unwrap_or(&c.dir).to_string_lossy().into_owned(),
            sha256: c.sha256.clone(),
            bytes: c.bytes,
            tested: c.manifest.tested,
        })
        .collect();
    Ok(NewPolicy {
        name,
        algorithm: first.manifest.learner.algorithm.name().to_owned(),
        env: first.manifest.env.id.clone(),
        observation_size: first.manifest.env.observation_size,
        action_size: first.manifest.env.action_size,
        checkpoints: rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::checkpoint::Manifest;
    use crate::learn::learner::LearnerConfig;
    use crate::learn::objectives::Algorithm;

    /// CPU time the calling thread has used.
    fn thread_cpu() -> std::time::Duration {
        let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: clock_gettime writes the timespec it is given.
        assert_eq!(unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) }, 0);
        std::time::Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
    }

    /// The inference thread waits for a request asleep: polling would hand its core to the
    /// idle-class training threads and leave it there until the next scheduler tick (the soak's
    /// Act tail). 20 ms of waiting must cost it almost no CPU (a 0.5 ms poll cost it 0.5 ms).
    #[test]
    fn the_inference_thread_waits_for_a_request_asleep() {
        let (tx, rx) = mpsc::sync_channel(4);
        let waiter = std::thread::spawn(move || {
            let before = thread_cpu();
            let got = next_request(&rx).map(|r| r.rows);
            (got, thread_cpu() - before, next_request(&rx).is_none())
        });
        std::thread::sleep(std::time::Duration::from_millis(20));
        let (reply, _answer) = oneshot::channel();
        let sent = std::time::Instant::now();
        tx.send(Request { observations: vec![0.0; 3], rows: 1, sample: false, reply, sent })
            .unwrap();
        drop(tx);
        let (got, cpu, ended) = waiter.join().unwrap();
        assert_eq!(got, Some(1), "the request arrives");
        assert!(ended, "None once every sender is gone");
        assert!(cpu < std::time::Duration::from_micros(200), "waiting took {cpu:?} of CPU");
    }

    /// A store in `dir` holding one freshly initialised policy; its id.
    async fn policy(dir: &Path) -> (Store, i64) {
        let store = Store::open(dir).await.unwrap();
        let config = LearnerConfig { hidden: vec![32, 32], ..LearnerConfig::new(Algorithm::CiqlA) };
        let spec = crate::sim::registry::spec("iiwa-lift-v1").unwrap();
        let learner = Learner::new(
            config.clone(),
            spec.observation_size,
            spec.action_size,
            0.5,
            tch::Device::Cpu,
            0,
        )
        .unwrap();
        let folder = dir.join("p").join("last");
        let manifest = Manifest {
            learner: config,
            env: spec,
            mean_confidence: 0.5,
            updates: 0,
            success_rate: None,
            tested: None,
        };
        let saved = checkpoint::save(&learner, &manifest, &folder).unwrap();
        let new = policy_of("p".into(), &[("last", saved)], dir).unwrap();
        assert_eq!(new.checkpoints[0].path, "p/last", "kept relative to the data folder");
        (store.clone(), store.insert_policy(&new).await.unwrap())
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_first_calls_load_a_checkpoint_once() {
        let dir = tempfile::tempdir().unwrap();
        let (store, id) = policy(dir.path()).await;
        let cache = Arc::new(PolicyCache::new(store, Artifacts::folder(dir.path()).unwrap()));
        let calls: Vec<_> = (0..32)
            .map(|i| {
                let cache = cache.clone();
                // Half ask for the default checkpoint, half name it.
                tokio::spawn(
                    async move { cache.get(id, if i % 2 == 0 { "" } else { "last" }).await },
                )
            })
            .collect();
        let mut loaded = Vec::new();
        for call in calls {
            loaded.push(call.await.unwrap().unwrap());
        }
        assert_eq!(cache.loads(), 1, "32 concurrent first calls, one load");
        assert!(loaded.iter().all(|l| Arc::ptr_eq(l, &loaded[0])));
        let actions = loaded[0].act(vec![0.0; 50], 1, false).await.unwrap();
        assert_eq!(actions.len(), 7);
        // A missing policy is an error for every caller and loads nothing.
        assert!(matches!(cache.get(id + 1, "").await, Err(Error::NotFound(_))));
        assert_eq!(cache.loads(), 1);
    }

    /// The calling thread's nice value, and whether it is in the idle scheduling class.
    fn this_threads_nice() -> (libc::c_int, bool) {
        // SAFETY: getpriority and sched_getscheduler on this thread's own id.
        unsafe {
            let nice = libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t);
            (nice, libc::sched_getscheduler(0) == libc::SCHED_IDLE)
        }
    }

    /// Found by the soak: videos rendered in software, evaluations and (in `serve`, whose
    /// embedded worker trains in the serving process) training at the priority of the
    /// inference threads raised Act's p99 on 2 cores (11.2 ms; 8.0 ms with videos and
    /// evaluations at nice 10; 6.1 ms with all three in SCHED_IDLE); they run in the idle
    /// class at nice 10, and so do the threads they start.
    #[tokio::test]
    async fn background_work_and_the_threads_it_starts_yield_to_serving() {
        let base = this_threads_nice();
        let background = (BACKGROUND_NICE.max(base.0), true);
        let (own, child) = in_background("evaluate", || {
            let child = std::thread::spawn(this_threads_nice).join().unwrap();
            Ok((this_threads_nice(), child))
        })
        .await
        .unwrap();
        assert_eq!((own, child), (background, background));
        let trained = on_background_thread("train", || {
            (this_threads_nice(), std::thread::current().name().map(str::to_owned))
        })
        .await
        .unwrap();
        assert_eq!(trained, (background, Some("train".to_owned())));
        // A panic on it is an answer, not a lost thread.
        let panicked = on_background_thread::<()>("train", || panic!("at step {}", 7)).await;
        assert_eq!(panicked, Err("at step 7".to_owned()));
        let rendered = crate::video::record::spawn(|| Ok(this_threads_nice()))
            .unwrap()
            .join()
            .unwrap()
            .unwrap();
        assert_eq!(rendered, background);
        // The caller's own thread keeps its priority.
        assert_eq!(this_threads_nice(), base);
    }

    #[tokio::test]
    async fn a_full_queue_refuses_instead_of_growing() {
        let dir = tempfile::tempdir().unwrap();
        let (store, id) = policy(dir.path()).await;
        let policy = store.policy(id).await.unwrap();
        let checkpoint = policy.checkpoints[0].clone();
        // A thread that is busy: nothing drains the queue.
        let (requests, _receiver) = mpsc::sync_channel(MAX_QUEUED_REQUESTS);
        let loaded = Loaded { policy, checkpoint, requests };
        let mut waiting = Vec::new();
        for _ in 0..MAX_QUEUED_REQUESTS {
            let (reply, answer) = oneshot::channel();
            let r = Request {
                observations: vec![0.0; 50],
                rows: 1,
                sample: false,
                reply,
                sent: std::time::Instant::now(),
            };
            loaded.requests.try_send(r).map_err(|_| ()).unwrap();
            waiting.push(answer);
        }
        match loaded.act(vec![0.0; 50], 1, false).await {
            Err(Error::ResourceExhausted(m)) => assert!(m.contains("retry"), "{m}"),
            other => panic!("{:?}", other.map(|a| a.len())),
        }
    }
}
