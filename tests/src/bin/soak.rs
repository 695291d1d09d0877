//! `soak`: ciqld for SOAK_MINUTES under robots' and users' load with faults mixed in on a
//! seeded schedule, then a report and the invariants checked. `make soak` runs it on both
//! backends; not part of `make test`. Every process is on loopback; it stops by itself.
//!
//! ```sh
//! cargo build --release --bins && target/release/soak --backend postgres --minutes 30 --out docs/soak
//! ```
//!
//! - postgres: a real PostgreSQL server, an S3-compatible bucket (s3s-fs), one `ciqld serve
//!   --max-concurrent-jobs 0` and two `ciqld worker`s, each worker's artifact cache on a
//!   small tmpfs. Faults: a worker SIGKILLed (and restarted), the API process SIGKILLed (and
//!   restarted), `pg_ctl restart -m immediate`, the bucket stopped for 30 s, a worker's cache
//!   disk filled for 30 s, a worker stopped (SIGSTOP) past its lease, then continued.
//! - sqlite: one `ciqld serve` training its own jobs, its data folder on a small tmpfs.
//!   Faults: its SIGKILL (and restart), the disk filled for 30 s.
//!
//! Load, at once: 8 Control streams at 20 Hz and 8 callers of batched Act (8 rows, 20 Hz),
//! every answer checked (its size, finite, in [-1, 1], and equal to the answer the policy gave
//! at the start for the same observation: the policy asked for); 2 users uploading (valid and
//! hostile), combining, scoring, creating short jobs and sweeps, watching jobs with a
//! disconnect and a resume from the last seq, cancelling, holding and releasing, evaluating
//! with a 1 s deadline and rendering videos dropped after their first chunk.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::grpc::{header, quick_settings, trajectory};
use pb::datasets_client::DatasetsClient;
use pb::job_event::Body;
use pb::jobs_client::JobsClient;
use pb::policies_client::PoliciesClient;
use pb::sweeps_client::SweepsClient;
use tonic::Code;
use tonic::transport::Channel;

const BUCKET: &str = "ciql";
const LEASE_S: f64 = 10.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Backend {
    Postgres,
    Sqlite,
}

struct Args {
    backend: Backend,
    minutes: f64,
    /// Seconds between faults, on average.
    fault_gap: f64,
    out: PathBuf,
    seed: u64,
    /// The nice value of the robots' threads (default 0). A robot is another machine; with
    /// `--robots-nice -10` its loop runs ahead of the users' simulated work and the server's
    /// processes on these cores, to tell the load generator's share of the latency from the
    /// service's (on 2 cores it made no difference: docs/operations.md).
    robots_nice: i32,
    /// Every robot ticks at the same instants (default: each at a phase of its own).
    robots_aligned: bool,
}

/// Whether a robot thread was refused its nice value (setpriority needs CAP_SYS_NICE for a
/// negative one); the report says which it ran at.
static ROBOTS_NICE_REFUSED: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

fn parse() -> Args {
    let minutes = std::env::var("SOAK_MINUTES").ok().and_then(|m| m.parse().ok()).unwrap_or(30.0);
    let mut args = Args {
        backend: Backend::Postgres,
        minutes,
        fault_gap: 150.0,
        out: PathBuf::from("soak-report"),
        seed: 1,
        robots_nice: 0,
        robots_aligned: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--backend" => {
                args.backend = match value().as_str() {
                    "postgres" => Backend::Postgres,
                    "sqlite" => Backend::Sqlite,
                    other => panic!("--backend postgres|sqlite, not {other}"),
                }
            }
            "--minutes" => args.minutes = value().parse().expect("--minutes M"),
            "--fault-gap" => args.fault_gap = value().parse().expect("--fault-gap SECONDS"),
            "--out" => args.out = PathBuf::from(value()),
            "--seed" => args.seed = value().parse().expect("--seed N"),
            "--robots-nice" => args.robots_nice = value().parse().expect("--robots-nice N"),
            "--robots-aligned" => args.robots_aligned = true,
            "-h" | "--help" => {
                println!(
                    "soak [--backend postgres|sqlite] [--minutes M (SOAK_MINUTES, 30)] [--fault-gap S (150)] [--out DIR] [--seed N] [--robots-nice N (0)] [--robots-aligned]"
                );
                std::process::exit(0);
            }
            other => panic!("unknown flag {other} (see --help)"),
        }
    }
    assert!(args.minutes > 0.0 && args.minutes <= 24.0 * 60.0, "--minutes in (0, 1440]");
    assert!((-20..=19).contains(&args.robots_nice), "--robots-nice in [-20, 19]");
    args
}

/// A small seeded generator for the schedule and the users' choices (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A ciqld process the soak starts, kills and restarts, logging into one file.
struct Proc {
    name: String,
    args: Vec<String>,
    env: Vec<(String, String)>,
    log: PathBuf,
    child: Option<Child>,
    starts: u32,
}

impl Proc {
    fn new(name: &str, args: Vec<String>, env: Vec<(String, String)>, dir: &Path) -> Proc {
        Proc {
            name: name.into(),
            args,
            env,
            log: dir.join(format!("{name}.log")),
            child: None,
            starts: 0,
        }
    }

    fn spawn(&mut self) {
        let log = std::fs::OpenOptions::new().create(true).append(true).open(&self.log).unwrap();
        // As an operator starts them: ciqld itself runs its training in the idle class.
        let child = ciql_tests::command("ciqld")
            .args(&self.args)
            .envs(self.env.iter().map(|(k, v)| (k, v)))
            .env("CIQL_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {}: {e}", self.name));
        self.child = Some(child);
        self.starts += 1;
    }

    fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    fn signal(&self, signal: libc::c_int) {
        if let Some(pid) = self.pid() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(pid as libc::pid_t, signal) };
        }
    }

    fn kill(&mut self) {
        self.signal(libc::SIGKILL);
        if let Some(mut child) = self.child.take() {
            let _ = child.wait();
        }
    }

    /// Whether it exited by itself (None: it runs).
    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.as_mut().and_then(|c| c.try_wait().ok().flatten())
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The answers a policy gave at the start, for checking every later answer.
#[derive(Clone)]
struct Reference {
    policy: i64,
    observation: Vec<f32>,
    action: Vec<f32>,
}

/// One fault, and how long the service took to serve again after it.
#[derive(Debug, Clone)]
struct Fault {
    kind: &'static str,
    target: String,
    at_s: f64,
    /// The fault's own length (the outage or the stop), seconds.
    held_s: f64,
    /// From the fault's end to the first probe that passed, seconds; None: never.
    recovered_after_s: Option<f64>,
}

#[derive(Default)]
struct Tally {
    /// (method, code) -> calls.
    calls: BTreeMap<(String, String), u64>,
    /// Answers with a code the call does not expect outside any fault window.
    unexpected: Vec<String>,
    /// The same inside a fault window (tolerated while the service recovers).
    during_faults: BTreeMap<(String, String), u64>,
    /// (t s, kind, ms) of each Act and Control answer.
    latency: Vec<(f64, &'static str, f64)>,
    /// Answers that were wrong (size, finite, bounds, another policy's).
    wrong: Vec<String>,
    /// Invariant violations found while running (a Watch resumed with a gap).
    violations: Vec<String>,
    datasets: Vec<(i64, String)>,
    jobs: Vec<i64>,
    /// The jobs at the end: by state, and the failed ones' messages.
    jobs_at_end: BTreeMap<String, u64>,
    failures: BTreeMap<String, u64>,
}

struct Shared {
    url: String,
    started: Instant,
    stop: AtomicBool,
    /// (start, end) of each fault window, seconds from the start; end None while open.
    windows: Mutex<Vec<(f64, Option<f64>)>>,
    tally: Mutex<Tally>,
    references: Vec<Reference>,
    hostile_sent: AtomicU64,
    /// The API's Act handling counters [`act_handling`], the last scrape of each of its
    /// processes by pid (a restarted API counts from 0 again); the report sums them.
    act_handling: Mutex<BTreeMap<u32, [f64; 3]>>,
    /// (t s, share of the CPUs' time the hypervisor took since the last sample): `steal` of
    /// /proc/stat every 5 s. On a virtual machine it is the one load the soak does not make.
    steal: Mutex<Vec<(f64, f64)>>,
    /// The seed of the robots' phases, or None where every robot ticks at the same instants
    /// (`--robots-aligned`).
    phases: Option<u64>,
}

fn code_name(code: Code) -> String {
    format!("{code:?}")
}

impl Shared {
    fn now(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// A 20 Hz ticker for one robot's loop. Robots are separate machines whose clocks keep no
    /// step with each other, so by default each loop (and each Control session it opens) starts
    /// at a phase of its own in the 50 ms period, drawn from the soak's seed; with
    /// `--robots-aligned` all sixteen tick at once, a burst of sixteen calls every 50 ms.
    fn robot_ticker(&self, rng: &mut Rng) -> tokio::time::Interval {
        let period = Duration::from_millis(50);
        let phase = match self.phases {
            Some(_) => Duration::from_micros(rng.below(50_000)),
            None => Duration::ZERO,
        };
        tokio::time::interval_at(tokio::time::Instant::now() + phase, period)
    }

    /// The generator of robot `index`'s phases ([`Shared::robot_ticker`]).
    fn robot_rng(&self, index: usize, kind: u64) -> Rng {
        // Wrapping, as the release build the soaks ran in computes it (and debug would panic).
        let spread = 0x9e37_79b9_7f4a_7c15u64.wrapping_mul(2 * index as u64 + kind + 1);
        let seed = self.phases.unwrap_or(0) ^ spread;
        Rng(seed | 1)
    }

    /// Whether `t` falls in a fault window (or the 2 s after one).
    fn in_fault(&self, t: f64) -> bool {
        self.windows.lock().unwrap().iter().any(|&(a, b)| t >= a && b.is_none_or(|b| t <= b + 2.0))
    }

    /// Records one call's outcome; `expected` are the codes it may answer in a healthy
    /// service besides OK.
    fn record(&self, method: &str, outcome: &Result<(), tonic::Status>, expected: &[Code]) {
        let t = self.now();
        let code = match outcome {
            Ok(()) => Code::Ok,
            Err(s) => s.code(),
        };
        let mut tally = self.tally.lock().unwrap();
        *tally.calls.entry((method.into(), code_name(code))).or_default() += 1;
        if code == Code::Ok || expected.contains(&code) {
            return;
        }
        if self.in_fault(t) {
            *tally.during_faults.entry((method.into(), code_name(code))).or_default() += 1;
        } else {
            let message =
                outcome.as_ref().err().map(|s| s.message().to_owned()).unwrap_or_default();
            tally.unexpected.push(format!("{t:.1} s {method}: {code:?} {message}"));
        }
    }

    fn latency(&self, kind: &'static str, took: Duration) {
        let t = self.now();
        self.tally.lock().unwrap().latency.push((t, kind, took.as_secs_f64() * 1e3));
    }

    fn wrong(&self, what: String) {
        let t = self.now();
        self.tally.lock().unwrap().wrong.push(format!("{t:.1} s {what}"));
    }

    fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

fn channel(url: &str) -> Channel {
    tonic::transport::Endpoint::from_shared(url.to_owned())
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .timeout(Duration::from_secs(30))
        .connect_lazy()
}

/// Checks an answer: its size, finite, within [-1, 1], and for the reference observation
/// the reference action.
fn check_actions(
    actions: &[f32],
    rows: usize,
    reference: &Reference,
    observed: &[f32],
) -> Result<(), String> {
    if actions.len() != rows * reference.action.len() {
        return Err(format!("{} numbers for {rows} rows", actions.len()));
    }
    if let Some(a) = actions.iter().find(|a| !a.is_finite() || a.abs() > 1.0) {
        return Err(format!("action {a} is not finite or outside [-1, 1]"));
    }
    let width = reference.observation.len();
    for (row, obs) in observed.chunks(width).enumerate() {
        if obs == reference.observation.as_slice() {
            let got = &actions[row * reference.action.len()..(row + 1) * reference.action.len()];
            let off =
                got.iter().zip(&reference.action).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            if off > 1e-4 {
                return Err(format!(
                    "policy {} answered {got:?} where it answered {:?} at the start",
                    reference.policy, reference.action
                ));
            }
        }
    }
    Ok(())
}

async fn act_caller(shared: Arc<Shared>, index: usize) {
    let reference = shared.references[index % shared.references.len()].clone();
    let mut client = PoliciesClient::new(channel(&shared.url));
    let mut tick = shared.robot_ticker(&mut shared.robot_rng(index, 0));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut n = 0u64;
    while !shared.stopping() {
        tick.tick().await;
        n += 1;
        let rows = 8;
        let mut observations = reference.observation.clone();
        for r in 1..rows {
            observations.extend(
                reference.observation.iter().map(|x| x + 0.01 * ((n as usize + r) % 7) as f32),
            );
        }
        let start = Instant::now();
        let request = pb::ActRequest {
            policy_id: reference.policy,
            observations: observations.clone(),
            ..Default::default()
        };
        let mut request = tonic::Request::new(request);
        request.set_timeout(Duration::from_secs(2));
        let answer = client.act(request).await;
        let took = start.elapsed();
        match answer {
            Ok(r) => {
                shared.latency("act", took);
                if let Err(e) =
                    check_actions(&r.into_inner().actions, rows, &reference, &observations)
                {
                    shared.wrong(format!("Act: {e}"));
                }
                shared.record("Policies/Act", &Ok(()), &[]);
            }
            Err(s) => {
                shared.record("Policies/Act", &Err(s), &[]);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

async fn control_loop(shared: Arc<Shared>, index: usize) {
    let reference = shared.references[index % shared.references.len()].clone();
    let mut client = PoliciesClient::new(channel(&shared.url));
    let mut phases = shared.robot_rng(index, 1);
    while !shared.stopping() {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let open =
            pb::ControlOpen { policy_id: reference.policy, rate_hz: 20.0, ..Default::default() };
        let _ =
            tx.send(pb::ControlRequest { item: Some(pb::control_request::Item::Open(open)) }).await;
        let mut answers =
            match client.control(tokio_stream::wrappers::ReceiverStream::new(rx)).await {
                Ok(r) => r.into_inner(),
                Err(s) => {
                    shared.record("Policies/Control", &Err(s), &[]);
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    continue;
                }
            };
        let mut tick = shared.robot_ticker(&mut phases);
        let mut n = 0u64;
        let ended: Result<(), tonic::Status> = loop {
            tick.tick().await;
            if shared.stopping() || n >= 2400 {
                break Ok(());
            }
            n += 1;
            let values = if n.is_multiple_of(2) {
                reference.observation.clone()
            } else {
                vec![0.05 * (n % 9) as f32; reference.observation.len()]
            };
            let start = Instant::now();
            let o = pb::ControlObservation { tick: n, values: values.clone() };
            if tx
                .send(pb::ControlRequest { item: Some(pb::control_request::Item::Observation(o)) })
                .await
                .is_err()
            {
                break Err(tonic::Status::unavailable("the request stream closed"));
            }
            match tokio::time::timeout(Duration::from_secs(2), answers.message()).await {
                Ok(Ok(Some(a))) => {
                    shared.latency("control", start.elapsed());
                    if a.tick != n {
                        shared.wrong(format!("Control: tick {} answered for {n}", a.tick));
                    }
                    if let Err(e) = check_actions(&a.action, 1, &reference, &values) {
                        shared.wrong(format!("Control: {e}"));
                    }
                }
                Ok(Ok(None)) => break Err(tonic::Status::unavailable("the stream ended")),
                Ok(Err(s)) => break Err(s),
                Err(_) => break Err(tonic::Status::deadline_exceeded("no answer within 2 s")),
            }
        };
        drop(tx);
        shared.record("Policies/Control", &ended, &[]);
        if ended.is_err() {
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}

/// The next event of a Watch within `wait`, which must follow `last` without a gap (a
/// violation is recorded otherwise); false once the stream ends or stays quiet.
async fn follow(
    shared: &Shared,
    stream: &mut tonic::Streaming<pb::JobEvent>,
    id: i64,
    last: &mut i64,
    wait: Duration,
) -> Result<bool, tonic::Status> {
    match tokio::time::timeout(wait, stream.message()).await {
        Ok(Ok(Some(e))) => {
            // seq 0 is the snapshot a Watch starts with.
            if e.seq != 0 {
                if e.seq != *last + 1 {
                    let gap = format!("job {id}: event {} after {}", e.seq, *last);
                    shared.tally.lock().unwrap().violations.push(gap);
                }
                *last = e.seq;
            }
            Ok(true)
        }
        Ok(Ok(None)) | Err(_) => Ok(false),
        Ok(Err(s)) => Err(s),
    }
}

struct User {
    shared: Arc<Shared>,
    rng: Rng,
    /// This user's number, and how many names it has made (names never collide).
    index: u64,
    names: u64,
    datasets: DatasetsClient<Channel>,
    jobs: JobsClient<Channel>,
    policies: PoliciesClient<Channel>,
    sweeps: SweepsClient<Channel>,
}

fn short_job(updates: u64) -> pb::TrainSettings {
    pb::TrainSettings {
        checkpoint_every: Some(100),
        report_every: Some(50),
        ..quick_settings(updates)
    }
}

impl User {
    fn name(&mut self, what: &str) -> String {
        self.names += 1;
        format!("soak-{what}-u{}-{}", self.index, self.names)
    }

    fn dataset_ids(&self) -> Vec<i64> {
        self.shared.tally.lock().unwrap().datasets.iter().map(|d| d.0).collect()
    }
    fn job_ids(&self) -> Vec<i64> {
        self.shared.tally.lock().unwrap().jobs.clone()
    }
    fn pick(&mut self, ids: &[i64]) -> Option<i64> {
        (!ids.is_empty()).then(|| ids[self.rng.below(ids.len() as u64) as usize])
    }

    async fn upload(&mut self, hostile: bool) {
        let seed = self.rng.next() % 1000;
        let len = 30 + self.rng.below(40) as usize;
        let mut t = trajectory(len, seed);
        if hostile {
            self.shared.hostile_sent.fetch_add(1, Ordering::Relaxed);
            match self.rng.below(3) {
                0 => t.observations[7] = f64::NAN,
                1 => {
                    t.actions.pop();
                }
                _ => t.observations.truncate(10),
            }
        }
        let messages = vec![
            header(&self.name("upload"), "iiwa-lift-v1", pb::DatasetFormat::Trajectories),
            pb::UploadRequest { item: Some(pb::upload_request::Item::Trajectory(t)) },
        ];
        let answer = self.datasets.upload(tokio_stream::iter(messages)).await;
        let expected: &[Code] = if hostile { &[Code::InvalidArgument] } else { &[] };
        match answer {
            Ok(r) if hostile => {
                let id = r.into_inner().dataset.map(|d| d.id).unwrap_or_default();
                self.shared.wrong(format!("a hostile upload was stored as dataset {id}"));
            }
            Ok(r) => {
                if let Some(d) = r.into_inner().dataset {
                    self.shared.tally.lock().unwrap().datasets.push((d.id, d.sha256));
                }
                self.shared.record("Datasets/Upload", &Ok(()), expected);
            }
            Err(s) if hostile && s.code() == Code::InvalidArgument => {
                self.shared.record("Datasets/Upload", &Err(s), expected)
            }
            Err(s) => self.shared.record("Datasets/Upload", &Err(s), expected),
        }
    }

    async fn combine(&mut self) {
        let ids = self.dataset_ids();
        let (Some(a), Some(b)) = (self.pick(&ids), self.pick(&ids)) else { return };
        if a == b {
            return;
        }
        let r = pb::CombineRequest {
            name: self.name("mix"),
            dataset_ids: vec![a, b],
            ..Default::default()
        };
        let answer = self.datasets.combine(r).await;
        if let Ok(d) = &answer {
            let d = d.get_ref();
            self.shared.tally.lock().unwrap().datasets.push((d.id, d.sha256.clone()));
        }
        if let Err(s) = &answer {
            eprintln!("soak: combining {a} and {b}: {s:?}");
        }
        self.shared.record("Datasets/Combine", &answer.map(drop), &[Code::FailedPrecondition]);
    }

    async fn score(&mut self) {
        let ids = self.dataset_ids();
        let Some(id) = self.pick(&ids) else { return };
        let outcome = async {
            let mut stream = self
                .datasets
                .score(pb::ScoreRequest { dataset_id: id, ..Default::default() })
                .await?
                .into_inner();
            while stream.message().await?.is_some() {}
            Ok(())
        }
        .await;
        self.shared.record("Datasets/Score", &outcome, &[]);
    }

    async fn create_job(&mut self) {
        let ids = self.dataset_ids();
        let Some(id) = self.pick(&ids) else { return };
        let r = pb::CreateJobRequest {
            algorithm: "ciql-a".into(),
            dataset_ids: vec![id],
            settings: Some(short_job(300 + 100 * self.rng.below(4))),
            seeds: vec![self.rng.below(100)],
            ..Default::default()
        };
        let answer = self.jobs.create(r).await;
        if let Ok(r) = &answer {
            self.shared.tally.lock().unwrap().jobs.extend(r.get_ref().jobs.iter().map(|j| j.id));
        }
        self.shared.record("Jobs/Create", &answer.map(drop), &[Code::ResourceExhausted]);
    }

    async fn create_sweep(&mut self) {
        let ids = self.dataset_ids();
        let Some(id) = self.pick(&ids) else { return };
        let r = pb::CreateSweepRequest {
            name: self.name("sweep"),
            algorithms: vec!["ciql-a".into(), "iq-learn".into()],
            dataset_ids: vec![id],
            seeds: vec![0],
            settings: Some(short_job(200)),
            ..Default::default()
        };
        let answer = self.sweeps.create(r).await;
        if let Ok(r) = &answer {
            self.shared
                .tally
                .lock()
                .unwrap()
                .jobs
                .extend(r.get_ref().jobs.iter().map(|j| j.job_id));
        }
        self.shared.record("Sweeps/Create", &answer.map(drop), &[Code::ResourceExhausted]);
    }

    /// Watches a job for a few events, disconnects, and resumes from the last seq: the
    /// events must continue without a gap.
    async fn watch_and_resume(&mut self) {
        let ids = self.job_ids();
        let Some(id) = self.pick(&ids) else { return };
        let outcome: Result<(), tonic::Status> = async {
            let mut stream =
                self.jobs.watch(pb::WatchJobRequest { id, after_seq: 0 }).await?.into_inner();
            let mut last = 0;
            for _ in 0..(2 + self.rng.below(6)) {
                if !follow(&self.shared, &mut stream, id, &mut last, Duration::from_secs(5)).await?
                {
                    break;
                }
            }
            drop(stream);
            let mut stream =
                self.jobs.watch(pb::WatchJobRequest { id, after_seq: last }).await?.into_inner();
            let until = Instant::now() + Duration::from_secs(5);
            while Instant::now() < until {
                if !follow(&self.shared, &mut stream, id, &mut last, Duration::from_secs(2)).await?
                {
                    break;
                }
            }
            Ok(())
        }
        .await;
        self.shared.record("Jobs/Watch", &outcome, &[]);
    }

    async fn cancel_or_hold(&mut self) {
        let ids = self.job_ids();
        let Some(id) = self.pick(&ids) else { return };
        let expected = [Code::FailedPrecondition];
        match self.rng.below(3) {
            0 => {
                let answer = self.jobs.cancel(pb::CancelJobRequest { id }).await;
                self.shared.record("Jobs/Cancel", &answer.map(drop), &expected);
            }
            _ => {
                let answer = self.jobs.hold(pb::HoldJobRequest { id }).await;
                let held = answer.is_ok();
                self.shared.record("Jobs/Hold", &answer.map(drop), &expected);
                if held {
                    tokio::time::sleep(Duration::from_secs(2 + self.rng.below(5))).await;
                    let answer = self.jobs.release(pb::ReleaseJobRequest { id }).await;
                    self.shared.record("Jobs/Release", &answer.map(drop), &expected);
                }
            }
        }
    }

    async fn evaluate_cut_short(&mut self) {
        let policy = self.shared.references
            [self.rng.below(self.shared.references.len() as u64) as usize]
            .policy;
        let mut request = tonic::Request::new(pb::EvaluateRequest {
            policy_id: policy,
            episodes: 20,
            horizon: 200,
            ..Default::default()
        });
        request.set_timeout(Duration::from_secs(1));
        let answer = self.policies.evaluate(request).await;
        self.shared.record(
            "Policies/Evaluate",
            &answer.map(drop),
            &[Code::DeadlineExceeded, Code::Cancelled],
        );
    }

    async fn render_dropped(&mut self) {
        let policy = self.shared.references
            [self.rng.below(self.shared.references.len() as u64) as usize]
            .policy;
        let outcome = async {
            let mut stream = self
                .policies
                .render(pb::RenderPolicyRequest {
                    policy_id: policy,
                    episodes: 1,
                    horizon: 60,
                    ..Default::default()
                })
                .await?
                .into_inner();
            let _first = tokio::time::timeout(Duration::from_secs(20), stream.message()).await;
            // Dropped after its first chunk (or 20 s): the render must stop, its slot free.
            Ok(())
        }
        .await;
        self.shared.record("Policies/Render", &outcome, &[Code::ResourceExhausted]);
    }

    async fn run(mut self) {
        while !self.shared.stopping() {
            match self.rng.below(20) {
                0..=2 => self.upload(false).await,
                3..=4 => self.upload(true).await,
                5 => self.combine().await,
                6 => self.score().await,
                7..=9 => self.create_job().await,
                10 => self.create_sweep().await,
                11..=13 => self.watch_and_resume().await,
                14..=15 => self.cancel_or_hold().await,
                16..=17 => self.evaluate_cut_short().await,
                _ => self.render_dropped().await,
            }
            let pause = 500 + self.rng.below(2500);
            tokio::time::sleep(Duration::from_millis(pause)).await;
        }
    }
}

/// A tmpfs of `mb` MiB at `dir` (root only); false where it cannot be mounted.
fn mount_tmpfs(dir: &Path, mb: u64) -> bool {
    std::fs::create_dir_all(dir).unwrap();
    std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={mb}m"), "tmpfs"])
        .arg(dir)
        .status()
        .is_ok_and(|s| s.success())
}

fn umount(dir: &Path) {
    let _ = std::process::Command::new("umount").arg("-l").arg(dir).status();
}

/// Fills the file system of `dir` with one file until it is full; the file's path.
fn fill(dir: &Path) -> PathBuf {
    use std::io::Write as _;
    let path = dir.join("soak-filler");
    let mut file = std::fs::File::create(&path).unwrap();
    let block = vec![0u8; 1 << 20];
    while file.write_all(&block).is_ok() {}
    let _ = file.flush();
    path
}

/// RSS (kB) and open files of `pid`.
/// The API's own Act handling times from its `/metrics`: (calls, under 2.5 ms, under 5 ms),
/// summed over the codes, from `ciql_grpc_server_handling_seconds{grpc_method="Act"}`'s
/// cumulative buckets. `None` while it does not answer.
fn act_handling(metrics_port: u16) -> Option<[f64; 3]> {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(("127.0.0.1", metrics_port)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    stream.write_all(b"GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").ok()?;
    let mut text = String::new();
    stream.read_to_string(&mut text).ok()?;
    let mut sums = [0.0; 3];
    for line in text.lines() {
        let Some(rest) = line.strip_prefix("ciql_grpc_server_handling_seconds_bucket{") else {
            continue;
        };
        if !rest.contains(r#"grpc_method="Act""#) {
            continue;
        }
        let slot = if rest.contains(r#"le="+Inf""#) {
            0
        } else if rest.contains(r#"le="0.0025""#) {
            1
        } else if rest.contains(r#"le="0.005""#) {
            2
        } else {
            continue;
        };
        sums[slot] += line.rsplit(' ').next()?.parse::<f64>().ok()?;
    }
    text.starts_with("HTTP/1.").then_some(sums)
}

/// (all, steal) jiffies of every CPU together, from /proc/stat's first line.
fn cpu_jiffies() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let fields: Vec<u64> =
        stat.lines().next()?.split_whitespace().skip(1).filter_map(|f| f.parse().ok()).collect();
    // user nice system idle iowait irq softirq steal (guest and guest_nice are inside user
    // and nice already).
    (fields.len() >= 8).then(|| (fields[..8].iter().sum(), fields[7]))
}

fn resources(pid: u32) -> Option<(u64, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches(" kB")
        .trim()
        .parse()
        .ok()?;
    let files = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some((rss, files))
}

/// Waits until `probe` passes (every 100 ms, at most `limit`); the time it took.
async fn until_ok<F, Fut>(limit: Duration, mut probe: F) -> Option<Duration>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let start = Instant::now();
    while start.elapsed() < limit {
        if probe().await {
            return Some(start.elapsed());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    None
}

/// One Act and one job listing both answer.
async fn serves(url: &str, policy: i64) -> bool {
    let ch = channel(url);
    let mut p = PoliciesClient::new(ch.clone());
    let mut j = JobsClient::new(ch);
    let act =
        pb::ActRequest { policy_id: policy, observations: vec![0.1; 50], ..Default::default() };
    let mut r = tonic::Request::new(act);
    r.set_timeout(Duration::from_secs(1));
    p.act(r).await.is_ok()
        && j.list(pb::ListJobsRequest { limit: 1, ..Default::default() }).await.is_ok()
}

fn healthy(file: &Path) -> bool {
    ciql_tests::command("ciqld")
        .args(["health", "--file"])
        .arg(file)
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Trains `n` small policies on a fresh dataset and returns each one's reference answer.
async fn references(url: &str, n: usize) -> Vec<Reference> {
    let ch = channel(url);
    let mut c = ciql_tests::grpc::Clients::new(ch, None);
    let d = c.dataset("soak-base", vec![trajectory(40, 0), trajectory(50, 1)]).await;
    let mut out = Vec::new();
    for seed in 0..n as u64 {
        let job = c
            .jobs
            .create(pb::CreateJobRequest {
                algorithm: "ciql-a".into(),
                dataset_ids: vec![d.id],
                settings: Some(quick_settings(200)),
                seeds: vec![seed],
                ..Default::default()
            })
            .await
            .expect("a reference job")
            .into_inner()
            .jobs[0]
            .id;
        let policy = match c.watch_to_end(job, 0).await.last().and_then(|e| e.body.clone()) {
            Some(Body::Finished(f)) if f.policy_id > 0 => f.policy_id,
            other => panic!("reference job {job} did not give a policy: {other:?}"),
        };
        let observation: Vec<f32> =
            (0..50).map(|i| ((i as f32) * 0.37 + seed as f32).sin() * 0.3).collect();
        let action = c
            .policies
            .act(pb::ActRequest {
                policy_id: policy,
                observations: observation.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner()
            .actions;
        out.push(Reference { policy, observation, action });
    }
    out
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() as f64 - 1.0) * q).round() as usize]
}

fn main() {
    let args = parse();
    let runtime =
        tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    // The robots on threads of their own: a robot is another machine, and the users' tasks
    // (building uploads, following Watch streams) must not delay the polling of a robot's
    // answer and so count in its latency.
    let nice = args.robots_nice;
    let robots = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("robots")
        .on_thread_start(move || {
            // On Linux a thread has a nice value of its own; `who` 0 is the calling thread.
            // SAFETY: setpriority only reads its arguments.
            if nice != 0 && unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } != 0 {
                ROBOTS_NICE_REFUSED.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .enable_all()
        .build()
        .unwrap();
    let code = runtime.block_on(soak(args, robots.handle().clone()));
    std::process::exit(code);
}

async fn soak(args: Args, robots: tokio::runtime::Handle) -> i32 {
    let work = tempfile::Builder::new().prefix("ciql-soak-").tempdir().unwrap();
    std::fs::create_dir_all(&args.out).unwrap();
    let logs = args.out.join(format!("{}-logs", name(args.backend)));
    let _ = std::fs::remove_dir_all(&logs);
    std::fs::create_dir_all(&logs).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("http://127.0.0.1:{port}");
    let mut rng = Rng(args.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);

    // The processes.
    let mut pg = None;
    let mut s3 = None;
    let mut mounts = Vec::new();
    let mut procs: Vec<Proc> = Vec::new();
    let mut health_files = Vec::new();
    let data = work.path().join("api");
    // The API's Prometheus metrics, for its own Act handling times beside the client's.
    let metrics_port =
        std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let api_args = |extra: &[String]| -> Vec<String> {
        let mut a: Vec<String> = ["serve", "--addr", &format!("127.0.0.1:{port}"), "--data-dir"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        a.push(data.display().to_string());
        a.push("--metrics-addr".into());
        a.push(format!("127.0.0.1:{metrics_port}"));
        a.extend_from_slice(extra);
        a
    };
    let mut disk: Option<PathBuf> = None;
    match args.backend {
        Backend::Postgres => {
            // Durable commits: the soak crashes it, and a commit it answered must survive.
            let server = ciql_tests::postgres::Postgres::start_durable();
            let db = server.database();
            let bucket = ciql_tests::s3::S3::start(&[BUCKET]);
            let env = bucket.env();
            let artifacts = format!("s3://{BUCKET}/soak");
            let extra: Vec<String> = [
                "--database",
                &db,
                "--artifacts",
                &artifacts,
                "--max-concurrent-jobs",
                "0",
                "--max-queued-jobs",
                "200",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            procs.push(Proc::new("api", api_args(&extra), env.clone(), &logs));
            for name in ["worker-1", "worker-2"] {
                let cache = work.path().join(format!("{name}-cache"));
                if mount_tmpfs(&cache, 384) {
                    mounts.push(cache.clone());
                    if disk.is_none() {
                        disk = Some(cache.clone());
                    }
                }
                let health = work.path().join(format!("{name}.health.json"));
                let worker_args: Vec<String> = [
                    "worker",
                    "--database",
                    &db,
                    "--artifacts",
                    &artifacts,
                    "--name",
                    name,
                    "--artifacts-cache",
                    cache.to_str().unwrap(),
                    "--max-concurrent-jobs",
                    "1",
                    "--job-threads",
                    "1",
                    "--lease-seconds",
                    &LEASE_S.to_string(),
                    "--heartbeat-seconds",
                    "2",
                    "--health-file",
                    health.to_str().unwrap(),
                ]
                .iter()
                .map(|s| s.to_string())
                .collect();
                procs.push(Proc::new(name, worker_args, env.clone(), &logs));
                health_files.push(health);
            }
            pg = Some(server);
            s3 = Some(bucket);
        }
        Backend::Sqlite => {
            if mount_tmpfs(&data, 768) {
                mounts.push(data.clone());
                disk = Some(data.clone());
            }
            let extra: Vec<String> = ["--max-concurrent-jobs", "1", "--max-queued-jobs", "200"]
                .iter()
                .map(|s| s.to_string())
                .collect();
            procs.push(Proc::new("api", api_args(&extra), vec![], &logs));
        }
    }
    for p in &mut procs {
        p.spawn();
    }
    let up = until_ok(Duration::from_secs(60), || async {
        let mut h = tonic_health::pb::health_client::HealthClient::new(channel(&url));
        h.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.is_ok()
    })
    .await;
    assert!(up.is_some(), "ciqld did not come up within 60 s; see {}", logs.display());
    eprintln!("soak: {} backend up at {url}; training the reference policies", name(args.backend));
    let references = references(&url, 2).await;

    let shared = Arc::new(Shared {
        url: url.clone(),
        started: Instant::now(),
        stop: AtomicBool::new(false),
        windows: Mutex::new(Vec::new()),
        tally: Mutex::new(Tally::default()),
        references,
        hostile_sent: AtomicU64::new(0),
        act_handling: Mutex::new(BTreeMap::new()),
        steal: Mutex::new(Vec::new()),
        phases: (!args.robots_aligned).then_some(args.seed),
    });
    let mut tasks = Vec::new();
    for i in 0..8 {
        tasks.push(robots.spawn(control_loop(shared.clone(), i)));
        tasks.push(robots.spawn(act_caller(shared.clone(), i)));
    }
    for u in 0..2u64 {
        let ch = channel(&url);
        let user = User {
            shared: shared.clone(),
            rng: Rng(args.seed.wrapping_add(u + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1),
            index: u,
            names: 0,
            datasets: DatasetsClient::new(ch.clone()),
            jobs: JobsClient::new(ch.clone()),
            policies: PoliciesClient::new(ch.clone()),
            sweeps: SweepsClient::new(ch),
        };
        tasks.push(tokio::spawn(user.run()));
    }

    // The faults, on the seeded schedule, and the resources every 5 s.
    let total = Duration::from_secs_f64(args.minutes * 60.0);
    let kinds: Vec<&'static str> = match args.backend {
        Backend::Postgres => vec![
            "kill-worker",
            "kill-api",
            "pg-restart",
            "bucket-stop",
            "disk-full",
            "stall-worker",
        ],
        Backend::Sqlite => vec!["kill-api", "disk-full"],
    };
    let rounds = (total.as_secs_f64() / args.fault_gap.max(40.0)).floor().max(1.0) as usize;
    let mut schedule: Vec<&'static str> = Vec::new();
    while schedule.len() < rounds {
        let mut round = kinds.clone();
        for i in (1..round.len()).rev() {
            round.swap(i, rng.below(i as u64 + 1) as usize);
        }
        schedule.extend(round);
    }
    schedule.truncate(rounds);
    let gap = total.as_secs_f64() / (schedule.len() as f64 + 1.0);
    let mut next_fault = gap * (0.8 + 0.4 * rng.unit());
    let mut faults: Vec<Fault> = Vec::new();
    // RSS and open files of every process every 5 s, on a task of its own (faults block
    // this loop for up to a minute).
    type Pids = Arc<Mutex<Vec<(String, Option<u32>)>>>;
    let pids: Pids = Arc::new(Mutex::new(Vec::new()));
    let refresh = |procs: &[Proc], pids: &Pids| {
        *pids.lock().unwrap() = procs.iter().map(|p| (p.name.clone(), p.pid())).collect();
    };
    refresh(&procs, &pids);
    type Samples = Arc<Mutex<Vec<(f64, String, u64, u64)>>>;
    let sampled: Samples = Arc::new(Mutex::new(Vec::new()));
    let sampler = {
        let (pids, sampled, shared) = (pids.clone(), sampled.clone(), shared.clone());
        tokio::spawn(async move {
            let mut jiffies = cpu_jiffies();
            while !shared.stopping() {
                let t = shared.now();
                let next = cpu_jiffies();
                if let (Some((all0, steal0)), Some((all1, steal1))) = (jiffies, next)
                    && all1 > all0
                {
                    let share = (steal1 - steal0) as f64 / (all1 - all0) as f64;
                    shared.steal.lock().unwrap().push((t, share));
                }
                jiffies = next;
                let now: Vec<(String, Option<u32>)> = pids.lock().unwrap().clone();
                for (name, pid) in now {
                    if let Some((rss, files)) = pid.and_then(resources) {
                        sampled.lock().unwrap().push((t, name.clone(), rss, files));
                    }
                    if let (Some(pid), "api") = (pid, name.as_str()) {
                        let scraped =
                            tokio::task::spawn_blocking(move || act_handling(metrics_port))
                                .await
                                .ok()
                                .flatten();
                        if let Some(sums) = scraped {
                            shared.act_handling.lock().unwrap().insert(pid, sums);
                        }
                    }
                }
                tokio::time::sleep(Duration::from_secs(5)).await;
            }
        })
    };
    let mut stayed_down = Vec::new();
    let mut worker_turn = 0usize;
    let mut last_sample = -10.0;
    let policy = shared.references[0].policy;
    while shared.now() < total.as_secs_f64() {
        let t = shared.now();
        if t - last_sample >= 5.0 {
            last_sample = t;
            for p in &mut procs {
                if let Some(status) = p.exited() {
                    stayed_down.push(format!("{} exited by itself at {t:.0} s: {status}", p.name));
                    p.spawn();
                }
            }
            refresh(&procs, &pids);
        }
        if t >= next_fault && !schedule.is_empty() {
            let kind = schedule.remove(0);
            let at = shared.now();
            shared.windows.lock().unwrap().push((at, None));
            let workers: Vec<usize> =
                (0..procs.len()).filter(|&i| procs[i].name.starts_with("worker")).collect();
            let w = (!workers.is_empty()).then(|| {
                worker_turn += 1;
                workers[worker_turn % workers.len()]
            });
            let mut target = String::from("api");
            let held_start = Instant::now();
            match kind {
                "kill-worker" => {
                    let w = w.unwrap();
                    target = procs[w].name.clone();
                    procs[w].kill();
                    tokio::time::sleep(Duration::from_secs(5)).await;
                    procs[w].spawn();
                }
                "kill-api" => {
                    procs[0].kill();
                    procs[0].spawn();
                }
                "pg-restart" => {
                    target = "postgres".into();
                    pg.as_ref().unwrap().restart_immediate();
                }
                "bucket-stop" => {
                    target = "bucket".into();
                    s3.as_mut().unwrap().stop();
                    tokio::time::sleep(Duration::from_secs(30)).await;
                    s3.as_mut().unwrap().restart();
                }
                "disk-full" => match &disk {
                    Some(dir) => {
                        target = dir.file_name().unwrap().to_string_lossy().into_owned();
                        let filler = fill(dir);
                        tokio::time::sleep(Duration::from_secs(30)).await;
                        let _ = std::fs::remove_file(filler);
                    }
                    None => target = "skipped: no tmpfs (not root)".into(),
                },
                "stall-worker" => {
                    let w = w.unwrap();
                    target = procs[w].name.clone();
                    procs[w].signal(libc::SIGSTOP);
                    tokio::time::sleep(Duration::from_secs_f64(LEASE_S + 5.0)).await;
                    procs[w].signal(libc::SIGCONT);
                }
                _ => unreachable!(),
            }
            let held_s = held_start.elapsed().as_secs_f64();
            refresh(&procs, &pids);
            let url = url.clone();
            let files = health_files.clone();
            let recovered = until_ok(Duration::from_secs(120), || {
                let url = url.clone();
                let files = files.clone();
                async move { serves(&url, policy).await && files.iter().all(|f| healthy(f)) }
            })
            .await;
            let end = shared.now();
            if let Some(w) = shared.windows.lock().unwrap().last_mut() {
                w.1 = Some(end);
            }
            if recovered.is_none() {
                stayed_down
                    .push(format!("{kind} ({target}) at {at:.0} s: not serving 120 s after"));
            }
            eprintln!(
                "soak: {:.0} s {kind} {target}: held {held_s:.1} s, serving again after {:?}",
                at, recovered
            );
            faults.push(Fault {
                kind,
                target,
                at_s: at,
                held_s,
                recovered_after_s: recovered.map(|d| d.as_secs_f64()),
            });
            next_fault = at + gap * (0.8 + 0.4 * rng.unit());
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    shared.stop.store(true, Ordering::Relaxed);
    let _ = sampler.await;
    let samples = sampled.lock().unwrap().clone();
    for task in tasks {
        let _ = tokio::time::timeout(Duration::from_secs(30), task).await;
    }
    eprintln!("soak: load stopped at {:.0} s; checking the invariants", shared.now());
    let invariants = check_invariants(&shared, &url, &procs, &data).await;
    if let Some(pid) = procs[0].pid()
        && let Some(sums) = act_handling(metrics_port)
    {
        shared.act_handling.lock().unwrap().insert(pid, sums);
    }
    let report = report(&args, &shared, &faults, &samples, &stayed_down, &invariants, &procs);
    let path = args.out.join(format!("{}.md", name(args.backend)));
    std::fs::write(&path, &report.0).unwrap();
    eprintln!("soak: report in {}", path.display());
    println!("{}", report.0);
    drop(procs);
    for m in mounts {
        umount(&m);
    }
    drop(s3);
    drop(pg);
    if report.1 { 0 } else { 1 }
}

fn name(b: Backend) -> &'static str {
    match b {
        Backend::Postgres => "postgres",
        Backend::Sqlite => "sqlite",
    }
}

/// The invariants at the end: (what, violations).
async fn check_invariants(
    shared: &Shared,
    url: &str,
    procs: &[Proc],
    data: &Path,
) -> Vec<(String, Vec<String>)> {
    let ch = channel(url);
    let mut datasets = DatasetsClient::new(ch.clone());
    let mut jobs = JobsClient::new(ch.clone());
    let mut policies = PoliciesClient::new(ch);
    let tally_datasets = shared.tally.lock().unwrap().datasets.clone();
    let mut out = Vec::new();

    let mut v = Vec::new();
    for (id, sha) in &tally_datasets {
        match datasets.get(pb::GetDatasetRequest { id: *id, ..Default::default() }).await {
            Ok(d) if &d.get_ref().sha256 == sha => {}
            Ok(d) => v.push(format!(
                "dataset {id}: sha256 {} now, {sha} when stored",
                d.get_ref().sha256
            )),
            Err(s) => v.push(format!("dataset {id}: {s}")),
        }
    }
    out.push((
        format!(
            "every stored dataset ({}) has the sha256 it was stored with",
            tally_datasets.len()
        ),
        v,
    ));

    // Let the running jobs end (at most 3 min), then look at every job.
    let deadline = Instant::now() + Duration::from_secs(180);
    let all = loop {
        let listed = jobs
            .list(pb::ListJobsRequest { limit: 1000, ..Default::default() })
            .await
            .map(|r| r.into_inner().jobs)
            .unwrap_or_default();
        let busy = listed
            .iter()
            .filter(|j| {
                j.state() == pb::JobState::Running || (j.state() == pb::JobState::Queued && !j.held)
            })
            .count();
        if busy == 0 || Instant::now() > deadline {
            break listed;
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
    };
    let (mut gaps, mut twice, mut policy_bad) = (Vec::new(), Vec::new(), Vec::new());
    for job in &all {
        let mut stream = match jobs.watch(pb::WatchJobRequest { id: job.id, after_seq: 0 }).await {
            Ok(s) => s.into_inner(),
            Err(s) => {
                gaps.push(format!("job {}: watch: {s}", job.id));
                continue;
            }
        };
        let mut events = Vec::new();
        while let Ok(Ok(Some(e))) =
            tokio::time::timeout(Duration::from_secs(3), stream.message()).await
        {
            events.push(e);
        }
        let seqs: Vec<i64> = events.iter().map(|e| e.seq).filter(|&s| s > 0).collect();
        if seqs != (1..=seqs.len() as i64).collect::<Vec<_>>() {
            gaps.push(format!("job {}: events {:?}", job.id, seqs));
        }
        // One worker at a time: each attempt's progress only moves forward, and no event of
        // an earlier attempt's worker comes after a later attempt started.
        let mut attempt = 0;
        let mut last_step = 0u64;
        for e in &events {
            match &e.body {
                Some(Body::Started(s)) => {
                    // Strictly increasing: a claim that failed before its start (the bucket
                    // unreachable while fetching) counts an attempt without a Started event.
                    if s.attempt as usize <= attempt {
                        twice
                            .push(format!("job {}: attempt {} after {attempt}", job.id, s.attempt));
                    }
                    attempt = s.attempt as usize;
                    last_step = s.resumed_from_step;
                }
                Some(Body::Progress(p)) => {
                    if p.step <= last_step {
                        twice.push(format!(
                            "job {}: progress {} after {last_step} (two writers)",
                            job.id, p.step
                        ));
                    }
                    last_step = p.step;
                }
                _ => {}
            }
        }
        if job.state() == pb::JobState::Succeeded {
            let act = pb::ActRequest {
                policy_id: job.policy_id,
                observations: vec![0.1; 50],
                ..Default::default()
            };
            match policies.act(act).await {
                Ok(r) if r.get_ref().actions.len() == 7 => {}
                Ok(r) => policy_bad.push(format!(
                    "job {}: policy {} gave {} numbers",
                    job.id,
                    job.policy_id,
                    r.get_ref().actions.len()
                )),
                Err(s) => policy_bad.push(format!("job {}: policy {}: {s}", job.id, job.policy_id)),
            }
            match policies.get(pb::GetPolicyRequest { id: job.policy_id }).await {
                Ok(p) if p.get_ref().checkpoints.iter().all(|c| c.sha256.len() == 64) => {}
                Ok(_) => policy_bad
                    .push(format!("policy {}: a checkpoint without its digest", job.policy_id)),
                Err(s) => policy_bad.push(format!("policy {}: {s}", job.policy_id)),
            }
        }
    }
    out.push((format!("every job's events ({} jobs) are numbered without a gap", all.len()), gaps));
    out.push((
        "every job was run by one worker at a time (attempts in order, progress never back)".into(),
        twice,
    ));
    {
        let mut t = shared.tally.lock().unwrap();
        for job in &all {
            *t.jobs_at_end.entry(format!("{:?}", job.state()).to_lowercase()).or_default() += 1;
            if job.state() == pb::JobState::Failed {
                *t.failures.entry(job.message.clone()).or_default() += 1;
            }
        }
    }
    let succeeded = all.iter().filter(|j| j.state() == pb::JobState::Succeeded).count();
    out.push((format!("every succeeded job's policy ({succeeded}) loads (its checkpoint digest checked on load) and acts"), policy_bad));
    let mut spools = Vec::new();
    if let Ok(entries) = std::fs::read_dir(data.join("tmp")) {
        spools.extend(
            entries.flatten().map(|e| format!("left in the upload spool: {}", e.path().display())),
        );
    }
    let _ = procs;
    out.push(("nothing is left in the upload spool".into(), spools));
    let t = shared.tally.lock().unwrap();
    out.push((
        "every Act and Control answer was right (size, finite, in [-1, 1], the asked policy's)"
            .into(),
        t.wrong.clone(),
    ));
    out.push(("every Watch resumed from its last seq without a gap".into(), t.violations.clone()));
    out
}

/// The report (markdown) and whether the soak passed.
/// The latency outside fault windows by how much CPU time the hypervisor took in the same
/// 5 s (the machine's `steal`): on a shared host it rises and falls with the neighbours'
/// load, which is no part of the service, so the report shows it beside each figure.
fn latency_by_steal(
    latency: &[(f64, &'static str, f64)],
    steal: &[(f64, f64)],
    outside: &dyn Fn(f64) -> bool,
) -> String {
    if steal.is_empty() {
        return String::new();
    }
    let mean = 100.0 * steal.iter().map(|s| s.1).sum::<f64>() / steal.len() as f64;
    let peak = 100.0 * steal.iter().map(|s| s.1).fold(0.0, f64::max);
    // A sample at t covers (t - 5 s, t].
    let steal_at = |time: f64| {
        let i = steal.partition_point(|s| s.0 < time);
        steal.get(i).or(steal.last()).map_or(0.0, |s| 100.0 * s.1)
    };
    let bands: [(&str, f64, f64); 3] =
        [("under 2%", 0.0, 2.0), ("2% to 10%", 2.0, 10.0), ("10% or more", 10.0, f64::MAX)];
    let mut out = format!(
        "The hypervisor took {mean:.1}% of the CPUs' time on average (`steal` in /proc/stat, sampled every 5 s; at most {peak:.1}% over 5 s). Latency outside fault windows by the steal of the 5 s it fell in:\n\n| steal | time (s) | act answers | act p50 | act p99 | control answers | control p99 |\n|---|---|---|---|---|---|---|\n"
    );
    for (label, low, high) in bands {
        let seconds =
            5.0 * steal.iter().filter(|s| (low..high).contains(&(100.0 * s.1))).count() as f64;
        let pick = |kind: &str| {
            let mut v: Vec<f64> = latency
                .iter()
                .filter(|l| l.1 == kind && outside(l.0) && (low..high).contains(&steal_at(l.0)))
                .map(|l| l.2)
                .collect();
            v.sort_by(f64::total_cmp);
            v
        };
        let (act, control) = (pick("act"), pick("control"));
        let _ = writeln!(
            out,
            "| {label} | {seconds:.0} | {} | {:.2} | {:.2} | {} | {:.2} |",
            act.len(),
            percentile(&act, 0.5),
            percentile(&act, 0.99),
            control.len(),
            percentile(&control, 0.99)
        );
    }
    out.push('\n');
    out
}

fn report(
    args: &Args,
    shared: &Shared,
    faults: &[Fault],
    samples: &[(f64, String, u64, u64)],
    stayed_down: &[String],
    invariants: &[(String, Vec<String>)],
    procs: &[Proc],
) -> (String, bool) {
    let t = shared.tally.lock().unwrap();
    let windows: Vec<(f64, f64)> = shared
        .windows
        .lock()
        .unwrap()
        .iter()
        .map(|&(a, b)| (a, b.unwrap_or(f64::MAX) + 2.0))
        .collect();
    let outside = |time: f64| !windows.iter().any(|&(a, b)| time >= a && time <= b);
    let mut r = String::new();
    let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpu
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .map(|l| l.trim_start_matches([' ', '\t', ':']).to_owned())
        .unwrap_or_default();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let _ = writeln!(r, "# Soak: {} backend, {:.0} minutes\n", name(args.backend), args.minutes);
    let profile = std::env::current_exe()
        .ok()
        .and_then(|e| {
            e.parent().and_then(|d| d.file_name()).map(|d| d.to_string_lossy().into_owned())
        })
        .unwrap_or_default();
    let _ = writeln!(
        r,
        "`soak --backend {} --minutes {} --seed {} --robots-nice {}{}` (binaries of target/{profile}) on {model}, {cores} cores; the robots' threads ran at nice {}, {}; the processes: {}.\n",
        name(args.backend),
        args.minutes,
        args.seed,
        args.robots_nice,
        if args.robots_aligned { " --robots-aligned" } else { "" },
        if ROBOTS_NICE_REFUSED.load(std::sync::atomic::Ordering::Relaxed) {
            "0 (setpriority was refused)".to_owned()
        } else {
            args.robots_nice.to_string()
        },
        if args.robots_aligned {
            "all sixteen ticking at the same instants"
        } else {
            "each ticking at a phase of its own in the 50 ms period (drawn from the seed)"
        },
        procs
            .iter()
            .map(|p| format!("{} (started {}x)", p.name, p.starts))
            .collect::<Vec<_>>()
            .join(", ")
    );

    let mut passed = true;
    let _ = writeln!(r, "## Invariants\n\n| invariant | violations |\n|---|---|");
    for (what, v) in invariants {
        passed &= v.is_empty();
        let _ = writeln!(
            r,
            "| {what} | {} |",
            if v.is_empty() {
                "0".to_owned()
            } else {
                format!(
                    "**{}**: {}",
                    v.len(),
                    v.iter().take(5).cloned().collect::<Vec<_>>().join("; ")
                )
            }
        );
    }
    passed &= t.unexpected.is_empty() && stayed_down.is_empty();
    let _ = writeln!(
        r,
        "| answers with a code the call does not expect, outside fault windows | {} |",
        if t.unexpected.is_empty() {
            "0".to_owned()
        } else {
            format!(
                "**{}**: {}",
                t.unexpected.len(),
                t.unexpected.iter().take(5).cloned().collect::<Vec<_>>().join("; ")
            )
        }
    );
    let _ = writeln!(
        r,
        "| processes that stayed down (exited by themselves, or not serving 120 s after a fault) | {} |",
        if stayed_down.is_empty() {
            "0".to_owned()
        } else {
            format!("**{}**: {}", stayed_down.len(), stayed_down.join("; "))
        }
    );

    // Latency.
    let mut lat = String::new();
    let mut act_ok = true;
    for kind in ["act", "control"] {
        let mut all: Vec<f64> = t.latency.iter().filter(|l| l.1 == kind).map(|l| l.2).collect();
        let mut calm: Vec<f64> =
            t.latency.iter().filter(|l| l.1 == kind && outside(l.0)).map(|l| l.2).collect();
        all.sort_by(f64::total_cmp);
        calm.sort_by(f64::total_cmp);
        let p99 = percentile(&calm, 0.99);
        if kind == "act" && (p99.is_nan() || p99 >= 5.0) {
            act_ok = false;
        }
        let _ = writeln!(
            lat,
            "| {kind} | {} | {:.2} | {:.2} | {:.2} | {} | {:.2} | {:.2} |",
            calm.len(),
            percentile(&calm, 0.5),
            p99,
            calm.last().copied().unwrap_or(f64::NAN),
            all.len(),
            percentile(&all, 0.99),
            all.last().copied().unwrap_or(f64::NAN)
        );
    }
    let _ = writeln!(
        r,
        "| Act p99 under 5 ms outside fault windows | {} |\n",
        if act_ok { "yes" } else { "**no**" }
    );
    let _ = writeln!(
        r,
        "## Latency (ms, the client's round trip on loopback)\n\n| call | answers outside faults | p50 | p99 | max | all answers | p99 | max |\n|---|---|---|---|---|---|---|---|\n{lat}"
    );
    let handling: Vec<[f64; 3]> = shared.act_handling.lock().unwrap().values().copied().collect();
    let calls: f64 = handling.iter().map(|h| h[0]).sum();
    if calls > 0.0 {
        let share = |i: usize| 100.0 * handling.iter().map(|h| h[i]).sum::<f64>() / calls;
        let _ = writeln!(
            r,
            "The API's own Act handling time (its `ciql_grpc_server_handling_seconds{{grpc_method=\"Act\"}}`, read from its /metrics every 5 s and summed over the {} API process(es) of the run, so up to 5 s of calls before each kill are missing; fault windows included): {calls:.0} calls, {:.2}% under 2.5 ms, {:.2}% under 5 ms.\n",
            handling.len(),
            share(1),
            share(2)
        );
    }
    let _ = write!(r, "{}", latency_by_steal(&t.latency, &shared.steal.lock().unwrap(), &outside));
    let _ = writeln!(r, "![latency](./{}-latency.png)\n", name(args.backend));

    // RSS flat.
    let mut res = String::new();
    let minutes = args.minutes * 60.0;
    let mut flat = true;
    for p in procs {
        let of = |a: f64, b: f64| {
            samples
                .iter()
                .filter(|s| s.1 == p.name && s.0 >= a && s.0 < b)
                .map(|s| s.2)
                .max()
                .unwrap_or(0)
        };
        let first = of(0.0, minutes.min(600.0));
        let last = of((minutes - 600.0).max(0.0), f64::MAX);
        let files_max = samples.iter().filter(|s| s.1 == p.name).map(|s| s.3).max().unwrap_or(0);
        let ratio = last as f64 / first.max(1) as f64;
        let ok = ratio <= 1.10;
        flat &= ok;
        let _ = writeln!(
            res,
            "| {} | {:.1} | {:.1} | {:.2}{} | {files_max} |",
            p.name,
            first as f64 / 1024.0,
            last as f64 / 1024.0,
            ratio,
            if ok { "" } else { " **over 1.10**" }
        );
    }
    let _ = writeln!(
        r,
        "## Resources\n\nPeak RSS of the first ten minutes against the last ten (each process's current pid, sampled every 5 s; a restarted process starts again low).\n\n| process | first 10 min peak RSS (MiB) | last 10 min peak (MiB) | ratio | open files, max |\n|---|---|---|---|---|\n{res}"
    );
    let _ = writeln!(
        r,
        "RSS flat (last ten minutes' peak within 10% of the first ten's): {}\n",
        if flat { "yes" } else { "**no**" }
    );
    let _ = writeln!(r, "![resources](./{}-resources.png)\n", name(args.backend));

    // Faults.
    let _ = writeln!(
        r,
        "## Faults\n\n| at (s) | fault | target | held (s) | serving again after (s) |\n|---|---|---|---|---|"
    );
    for f in faults {
        let _ = writeln!(
            r,
            "| {:.0} | {} | {} | {:.1} | {} |",
            f.at_s,
            f.kind,
            f.target,
            f.held_s,
            f.recovered_after_s.map_or("**never (120 s)**".to_owned(), |s| format!("{s:.1}"))
        );
    }
    let _ = writeln!(
        r,
        "\n\"Serving again\": an Act and a job listing answer through the API and every worker's health check passes.\n"
    );

    // Jobs.
    let _ = writeln!(r, "## Jobs at the end\n\n| state | jobs |\n|---|---|");
    for (state, n) in &t.jobs_at_end {
        let _ = writeln!(r, "| {state} | {n} |");
    }
    for (why, n) in &t.failures {
        let _ = writeln!(r, "\nFailed ({n}): {why}");
    }
    let _ = writeln!(r);

    // Calls.
    let _ = writeln!(r, "## Calls by method and code\n\n| method | code | calls |\n|---|---|---|");
    for ((m, c), n) in &t.calls {
        let _ = writeln!(r, "| {m} | {c} | {n} |");
    }
    let _ = writeln!(
        r,
        "\nOf them inside fault windows (and the 2 s after), with a code the call does not expect when healthy (tolerated: the service was recovering):\n\n| method | code | calls |\n|---|---|---|"
    );
    for ((m, c), n) in &t.during_faults {
        let _ = writeln!(r, "| {m} | {c} | {n} |");
    }
    let _ = writeln!(
        r,
        "\nHostile uploads sent: {} (each refused with INVALID_ARGUMENT, none stored).\n",
        shared.hostile_sent.load(Ordering::Relaxed)
    );
    drop(t);
    draw_latency(&args.out.join(format!("{}-latency.png", name(args.backend))), shared, &windows);
    draw_resources(
        &args.out.join(format!("{}-resources.png", name(args.backend))),
        samples,
        &windows,
    );
    passed &= act_ok && flat;
    let _ = writeln!(r, "**Result: {}**", if passed { "passed" } else { "FAILED" });
    (r, passed)
}

fn fonts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}

/// Act and Control latency over time: p50, p99 and max per 30 s, fault windows shaded.
fn draw_latency(path: &Path, shared: &Shared, windows: &[(f64, f64)]) {
    use plotters::prelude::*;
    fonts();
    let t = shared.tally.lock().unwrap();
    let end = t.latency.iter().map(|l| l.0).fold(1.0, f64::max);
    let size = (1200, 600);
    let mut pixels = vec![0u8; (size.0 * size.1 * 3) as usize];
    let root = BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area();
    root.fill(&WHITE).unwrap();
    let mut chart = ChartBuilder::on(&root)
        .caption("Act (batch 8) and Control latency, ms (log scale), per 30 s", ("sans-serif", 22))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..end / 60.0, (0.1f64..2000.0).log_scale())
        .unwrap();
    chart.configure_mesh().x_desc("minutes").y_desc("ms").draw().unwrap();
    for &(a, b) in windows {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(a / 60.0, 0.1), (b.min(end) / 60.0, 2000.0)],
                RGBColor(255, 220, 200).filled(),
            )))
            .unwrap();
    }
    let colours = [("act", BLUE), ("control", RGBColor(0, 150, 0))];
    for (kind, colour) in colours {
        for (q, width, label) in [(0.5, 1, "p50"), (0.99, 2, "p99"), (1.0, 1, "max")] {
            let mut points = Vec::new();
            let mut start = 0.0;
            while start < end {
                let mut v: Vec<f64> = t
                    .latency
                    .iter()
                    .filter(|l| l.1 == kind && l.0 >= start && l.0 < start + 30.0)
                    .map(|l| l.2)
                    .collect();
                if !v.is_empty() {
                    v.sort_by(f64::total_cmp);
                    points.push(((start + 15.0) / 60.0, percentile(&v, q).max(0.1)));
                }
                start += 30.0;
            }
            let style = ShapeStyle {
                color: colour.mix(if q == 1.0 { 0.4 } else { 1.0 }),
                filled: false,
                stroke_width: width,
            };
            chart
                .draw_series(LineSeries::new(points, style))
                .unwrap()
                .label(format!("{kind} {label}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .unwrap();
    root.present().unwrap();
    drop(chart);
    drop(root);
    save_png(path, &pixels, size);
}

/// Writes RGB `pixels` of `size` as a PNG.
fn save_png(path: &Path, pixels: &[u8], size: (u32, u32)) {
    let file = std::fs::File::create(path).unwrap();
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), size.0, size.1);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().unwrap();
    writer.write_image_data(pixels).unwrap();
    writer.finish().unwrap();
}

/// RSS and open files of each process over time.
fn draw_resources(path: &Path, samples: &[(f64, String, u64, u64)], windows: &[(f64, f64)]) {
    use plotters::prelude::*;
    fonts();
    let end = samples.iter().map(|s| s.0).fold(1.0, f64::max);
    let rss_max = samples.iter().map(|s| s.2 as f64 / 1024.0).fold(10.0, f64::max) * 1.1;
    let files_max = samples.iter().map(|s| s.3 as f64).fold(10.0, f64::max) * 1.1;
    let size = (1200, 800);
    let mut pixels = vec![0u8; (size.0 * size.1 * 3) as usize];
    let root = BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area();
    root.fill(&WHITE).unwrap();
    let (upper, lower) = root.split_vertically(400);
    let mut names: Vec<&String> = samples.iter().map(|s| &s.1).collect();
    names.sort();
    names.dedup();
    let palette = [BLUE, RED, RGBColor(0, 150, 0), MAGENTA];
    for (area, title, max, pick) in
        [(&upper, "RSS, MiB", rss_max, 0usize), (&lower, "open files", files_max, 1usize)]
    {
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..end / 60.0, 0.0..max)
            .unwrap();
        chart.configure_mesh().x_desc("minutes").draw().unwrap();
        for &(a, b) in windows {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(a / 60.0, 0.0), (b.min(end) / 60.0, max)],
                    RGBColor(255, 220, 200).filled(),
                )))
                .unwrap();
        }
        for (i, n) in names.iter().enumerate() {
            let colour = palette[i % palette.len()];
            let points: Vec<(f64, f64)> = samples
                .iter()
                .filter(|s| &&s.1 == n)
                .map(|s| (s.0 / 60.0, if pick == 0 { s.2 as f64 / 1024.0 } else { s.3 as f64 }))
                .collect();
            chart
                .draw_series(LineSeries::new(points, colour.stroke_width(2)))
                .unwrap()
                .label(n.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .unwrap();
    }
    root.present().unwrap();
    drop((upper, lower, root));
    save_png(path, &pixels, size);
}
