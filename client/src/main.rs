//! `ciql`: the thin command-line client of ciqld. It speaks gRPC only; it links neither
//! libtorch nor MuJoCo, so it builds in a minute and runs anywhere.
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use tonic::transport::{Channel, Endpoint};

mod commands;

/// ciql talks to a ciqld server: datasets of demonstrations, training jobs, policies.
#[derive(Debug, Parser)]
#[command(name = "ciql", version, propagate_version = true)]
struct Cli {
    /// ciqld's address, as http://HOST:PORT (or https:// where ciqld serves TLS).
    #[arg(long, global = true, env = "CIQL_ADDR", default_value = "http://127.0.0.1:50051")]
    addr: String,

    /// Bearer token, when ciqld requires one (sent on every call except health).
    #[arg(long, global = true, env = "CIQL_TOKEN", hide_env_values = true)]
    token: Option<String>,

    /// Print JSON for scripts instead of human-readable text.
    #[arg(long, global = true)]
    json: bool,

    /// Seconds to wait for the connection to ciqld.
    #[arg(long, global = true, default_value_t = 5.0)]
    connect_timeout: f64,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Ask ciqld's gRPC health service; prints SERVING (exit 0) or the status it reports
    /// (exit 1).
    Health {
        /// The service to ask about; empty means the server as a whole.
        #[arg(long, default_value = "")]
        service: String,
    },
    /// Show ciqld's version, its libtorch and MuJoCo versions, devices and schema version.
    Info,
}

/// How a command connects: shared by every command module.
pub struct Conn {
    pub channel: Channel,
    pub token: Option<String>,
    pub json: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let runtime = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("ciql: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli)) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("ciql: {e:#}");
            ExitCode::FAILURE
        }
    }
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let endpoint = Endpoint::from_shared(cli.addr.clone())
        .with_context(|| format!("--addr {:?} is not a valid URI", cli.addr))?
        .connect_timeout(std::time::Duration::from_secs_f64(cli.connect_timeout));
    let channel = endpoint
        .connect()
        .await
        .with_context(|| format!("cannot connect to ciqld at {}", cli.addr))?;
    let conn = Conn { channel, token: cli.token, json: cli.json };
    match cli.command {
        Command::Health { service } => commands::health(&conn, service).await,
        Command::Info => commands::info(&conn).await,
    }
}
