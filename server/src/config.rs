//! Configuration of `ciqld serve`. Parsed by clap in the binary (flags, or the environment
//! variables named beside them), passed down as plain data.
use std::net::SocketAddr;
use std::path::PathBuf;

/// Where ciqld listens, where it keeps its state, who may call it, and its limits.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeConfig {
    /// Address to listen on for gRPC (host:port); port 0 picks a free port, which ciqld
    /// prints on its first line of output as `ciqld: listening on HOST:PORT`.
    #[arg(long, env = "CIQL_LISTEN", default_value = "127.0.0.1:50051")]
    pub addr: SocketAddr,

    /// Folder holding the SQLite database (ciql.db, in WAL mode, unless --database names
    /// another) and the checkpoint files; created when missing.
    #[arg(long, env = "CIQL_DATA_DIR", default_value = "ciql-data")]
    pub data_dir: PathBuf,

    /// The database: sqlite://PATH (default: DATA_DIR/ciql.db) or
    /// postgres://USER[:PASSWORD]@HOST[:PORT]/NAME (the database must exist; ciqld applies
    /// its migrations). Give the password through the environment, not the command line.
    #[arg(long, env = "CIQL_DATABASE", hide_env_values = true, value_parser = crate::store::Database::parse)]
    pub database: Option<crate::store::Database>,

    /// The artifact store: checkpoints and saved runs (`jobs/ID/`). A folder (default: the
    /// data folder; with workers on other machines, a shared volume or network filesystem,
    /// the same path for all) or an S3-compatible bucket, s3://BUCKET[/PREFIX] (credentials,
    /// region and endpoint from AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION,
    /// AWS_ENDPOINT_URL; AWS_ALLOW_HTTP=true for a plain-HTTP endpoint).
    #[arg(long, env = "CIQL_ARTIFACTS", value_parser = crate::artifacts::Location::parse)]
    pub artifacts: Option<crate::artifacts::Location>,

    /// With a bucket: the local copy that jobs train in and policies load from (default:
    /// DATA_DIR/artifacts).
    #[arg(long, env = "CIQL_ARTIFACTS_CACHE")]
    pub artifacts_cache: Option<PathBuf>,

    #[command(flatten)]
    pub worker: WorkerIdentity,

    /// Bearer token every RPC must carry (`authorization: Bearer TOKEN`), except the health
    /// service. Unset: no token is asked for (bind to loopback then).
    #[arg(long, env = "CIQL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,

    /// Read the token from this file instead (trailing whitespace ignored).
    #[arg(long, env = "CIQL_TOKEN_FILE", conflicts_with = "token")]
    pub token_file: Option<PathBuf>,

    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, env = "CIQL_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,

    /// PEM private key of --tls-cert.
    #[arg(long, env = "CIQL_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,

    /// Largest gRPC message accepted, bytes (an upload chunk, an act batch).
    #[arg(long, env = "CIQL_MAX_MESSAGE_BYTES", default_value_t = 16 << 20)]
    pub max_message_bytes: usize,

    /// Largest dataset upload, bytes (all chunks or trajectories together).
    #[arg(long, env = "CIQL_MAX_UPLOAD_BYTES", default_value_t = 1 << 30)]
    pub max_upload_bytes: u64,

    /// Longest trajectory accepted, actions.
    #[arg(long, env = "CIQL_MAX_TRAJECTORY_LENGTH", default_value_t = 10_000)]
    pub max_trajectory_length: usize,

    /// Demonstration transitions one dataset may hold (an upload, a generated set, a
    /// combination), at most. Checked from the file's declared shapes before anything is read.
    #[arg(long, env = "CIQL_MAX_DATASET_TRANSITIONS", default_value_t = 1_000_000)]
    pub max_dataset_transitions: usize,

    /// Bytes all uploads in progress may hold together, spooled or parsed; an upload that
    /// would pass it is RESOURCE_EXHAUSTED (retry when others finish).
    #[arg(long, env = "CIQL_MAX_INFLIGHT_UPLOAD_BYTES", default_value_t = 1 << 30)]
    pub max_inflight_upload_bytes: u64,

    /// Memory one training job may need, bytes, by the estimate from its settings and its
    /// demonstrations; a job over it is refused when created. Default: half the machine's RAM.
    #[arg(long, env = "CIQL_MAX_JOB_MEMORY")]
    pub max_job_memory: Option<u64>,

    /// A job that was running when the process died this many times is failed instead of
    /// resumed again (a job that crashes the server must not crash it at every start).
    #[arg(long, env = "CIQL_MAX_JOB_CRASHES", default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_job_crashes: u32,

    /// Jobs training at once; default one per two cores (at least one). 0: this server
    /// trains nothing (workers do: `ciqld worker`).
    #[arg(long, env = "CIQL_MAX_CONCURRENT_JOBS")]
    pub max_concurrent_jobs: Option<usize>,

    /// Jobs waiting in the queue, at most.
    #[arg(long, env = "CIQL_MAX_QUEUED_JOBS", default_value_t = 1000)]
    pub max_queued_jobs: usize,

    /// Serve Prometheus metrics (text format) on this address, e.g. 127.0.0.1:9464; off
    /// unless set. Every path answers with the metrics; see the README's table.
    #[arg(long, env = "CIQL_METRICS_ADDR")]
    pub metrics_addr: Option<SocketAddr>,
}

impl ServeConfig {
    /// The token, from --token or --token-file.
    pub fn token(&self) -> anyhow::Result<Option<String>> {
        use anyhow::Context as _;
        let token = match (&self.token, &self.token_file) {
            (Some(t), _) => Some(t.clone()),
            (None, Some(path)) => Some(
                std::fs::read_to_string(path)
                    .with_context(|| format!("reading --token-file {}", path.display()))?
                    .trim_end()
                    .to_owned(),
            ),
            (None, None) => None,
        };
        if token.as_deref() == Some("") {
            anyhow::bail!("the token is empty");
        }
        Ok(token)
    }

    /// The database this server uses: `--database`, else DATA_DIR/ciql.db.
    pub fn database(&self) -> crate::store::Database {
        self.database.clone().unwrap_or_else(|| crate::store::Database::in_folder(&self.data_dir))
    }

    /// Where checkpoints and saved runs live: `--artifacts`, else the data folder.
    pub fn artifacts(&self) -> crate::artifacts::Location {
        self.artifacts
            .clone()
            .unwrap_or_else(|| crate::artifacts::Location::Folder(self.data_dir.clone()))
    }

    /// The local copy of a bucket: `--artifacts-cache`, else DATA_DIR/artifacts.
    pub fn artifacts_cache(&self) -> PathBuf {
        self.artifacts_cache.clone().unwrap_or_else(|| self.data_dir.join("artifacts"))
    }

    /// --max-job-memory, or half the physical memory.
    pub fn job_memory(&self) -> u64 {
        self.max_job_memory.unwrap_or_else(|| physical_memory() / 2)
    }

    pub fn concurrent_jobs(&self) -> usize {
        concurrent_jobs(self.max_concurrent_jobs)
    }
}

/// How a process that trains jobs names itself and holds them.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerIdentity {
    /// This process's name as a worker, stored with each job it runs (`ciql job` shows it).
    /// Unique among the processes sharing a database; a restarted worker with the same name
    /// takes its interrupted jobs back at once (others wait for their leases to run out).
    /// Default: HOST-PID.
    #[arg(long, env = "CIQL_WORKER_NAME")]
    pub name: Option<String>,

    /// Seconds a claimed job stays held without renewal: after a worker dies, another
    /// takes its jobs over this long after its last heartbeat.
    #[arg(long, env = "CIQL_LEASE_SECONDS", default_value_t = 30.0, value_parser = positive_seconds)]
    pub lease_seconds: f64,

    /// Seconds between lease renewals (which also pick up cancel requests); well under
    /// --lease-seconds.
    #[arg(long, env = "CIQL_HEARTBEAT_SECONDS", default_value_t = 5.0, value_parser = positive_seconds)]
    pub heartbeat_seconds: f64,
}

fn positive_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.1..=86_400.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a number of seconds in [0.1, 86400]")),
    }
}

impl WorkerIdentity {
    /// --name, or HOST-PID.
    pub fn name(&self) -> String {
        self.name.clone().unwrap_or_else(|| {
            let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_owned())
                .ok()
                .filter(|h| !h.is_empty())
                .unwrap_or_else(|| "localhost".to_owned());
            format!("{host}-{}", std::process::id())
        })
    }

    /// Checks the heartbeat beats well within the lease.
    pub fn check(&self) -> anyhow::Result<()> {
        if self.heartbeat_seconds * 2.0 > self.lease_seconds {
            anyhow::bail!(
                "--heartbeat-seconds {} must be at most half of --lease-seconds {}: a lease must outlive a missed beat",
                self.heartbeat_seconds,
                self.lease_seconds
            );
        }
        if self.name.as_deref().is_some_and(|n| n.is_empty() || n.len() > 200) {
            anyhow::bail!("--name must have 1 to 200 characters");
        }
        Ok(())
    }
}

/// `ciqld worker`: trains jobs from a shared database; serves nothing.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerConfig {
    /// The database every process of the cluster shares: postgres://USER[:PASSWORD]@HOST/NAME
    /// (sqlite://PATH works too, for one machine).
    #[arg(long, env = "CIQL_DATABASE", hide_env_values = true, value_parser = crate::store::Database::parse)]
    pub database: crate::store::Database,

    /// The artifact store every process reaches (the same as ciqld serve's --artifacts): a
    /// folder, or s3://BUCKET[/PREFIX] (AWS_* variables as for ciqld serve).
    #[arg(long, env = "CIQL_ARTIFACTS", value_parser = crate::artifacts::Location::parse)]
    pub artifacts: crate::artifacts::Location,

    /// With a bucket: the local copy jobs train in (default: TMPDIR/ciql-artifacts-NAME).
    #[arg(long, env = "CIQL_ARTIFACTS_CACHE")]
    pub artifacts_cache: Option<PathBuf>,

    #[command(flatten)]
    pub worker: WorkerIdentity,

    /// Jobs training at once; default one per two cores (at least one).
    #[arg(long, env = "CIQL_MAX_CONCURRENT_JOBS")]
    pub max_concurrent_jobs: Option<usize>,

    /// As ciqld serve's: a job whose process died this many times while it ran fails.
    #[arg(long, env = "CIQL_MAX_JOB_CRASHES", default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_job_crashes: u32,

    /// Threads each job trains with; default: the cores this process may use over
    /// --max-concurrent-jobs. Set it where several workers share one machine.
    #[arg(long, env = "CIQL_JOB_THREADS", value_parser = clap::value_parser!(u32).range(1..=256))]
    pub job_threads: Option<u32>,

    /// Write this worker's health at every heartbeat to this file (JSON: the beat's time, the
    /// last time the database answered, the leases held), for `ciqld health --file` in a
    /// container's health check.
    #[arg(long, env = "CIQL_HEALTH_FILE")]
    pub health_file: Option<PathBuf>,

    /// Serve Prometheus metrics (text format) on this address, e.g. 127.0.0.1:9464; off
    /// unless set. Every path answers with the metrics; see the README's table.
    #[arg(long, env = "CIQL_METRICS_ADDR")]
    pub metrics_addr: Option<SocketAddr>,
}

/// One job per two cores (at least one) where not set.
pub fn concurrent_jobs(set: Option<usize>) -> usize {
    set.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get() / 2).max(1))
}

/// The machine's physical memory, bytes (4 GiB where the system does not say).
pub fn physical_memory() -> u64 {
    // SAFETY: sysconf only reads system configuration values.
    let (pages, page) =
        unsafe { (libc::sysconf(libc::_SC_PHYS_PAGES), libc::sysconf(libc::_SC_PAGESIZE)) };
    if pages > 0 && page > 0 { pages as u64 * page as u64 } else { 4 << 30 }
}
