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

    /// Folder holding the SQLite database (ciql.db, in WAL mode) and the checkpoint files;
    /// created when missing.
    #[arg(long, env = "CIQL_DATA_DIR", default_value = "ciql-data")]
    pub data_dir: PathBuf,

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

    /// Jobs training at once; default one per two cores (at least one).
    #[arg(long, env = "CIQL_MAX_CONCURRENT_JOBS")]
    pub max_concurrent_jobs: Option<usize>,

    /// Jobs waiting in the queue, at most.
    #[arg(long, env = "CIQL_MAX_QUEUED_JOBS", default_value_t = 1000)]
    pub max_queued_jobs: usize,
}

impl ServeConfig {
    /// The token, from --token or --token-file.
    pub fn token(&self) -> anyhow::Result<Option<String>> {
        use anyhow::Context as _;
        let token = match (&self.token, &self.token_file) {
            (Some(t), _) => Some(t.clone()),
            (None, Some(path)) => Some(std::fs::read_to_string(path).with_context(|| format!("reading --token-file {}", path.display()))?.trim_end().to_owned()),
            (None, None) => None,
        };
        if token.as_deref() == Some("") {
            anyhow::bail!("the token is empty");
        }
        Ok(token)
    }

    pub fn concurrent_jobs(&self) -> usize {
        self.max_concurrent_jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get() / 2).max(1))
    }
}
