//! Configuration of `ciqld serve`. Parsed by clap in the binary, passed down as plain data.
use std::net::SocketAddr;
use std::path::PathBuf;

/// Where ciqld listens and keeps its state.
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
}
