//! `ciqld`: the ciql server binary. Parses the command line and hands over to the library.
use std::io::Write as _;
use std::time::Instant;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use tokio::net::TcpListener;
use tokio::signal::unix::{signal, SignalKind};

use ciql_server::api::{self, Context};
use ciql_server::config::ServeConfig;
use ciql_server::store::Store;

/// ciqld stores demonstrations, trains policies with Confidence-based Inverse soft-Q
/// Learning against a MuJoCo simulation of a KUKA IIWA arm, and serves them over gRPC.
#[derive(Debug, Parser)]
#[command(name = "ciqld", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Open (or create) the database in the data folder, apply migrations, and serve gRPC
    /// (ciql.v1, grpc.health.v1, reflection) until SIGINT or SIGTERM.
    Serve(ServeConfig),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("CIQL_LOG")
                .unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match cli.command {
        Command::Serve(config) => {
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            runtime.block_on(serve(config))
        }
    }
}

async fn serve(config: ServeConfig) -> anyhow::Result<()> {
    let started = Instant::now();
    let store = Store::open(&config.data_dir).await?;
    let start_id = store.record_start(ciql_server::VERSION, std::process::id()).await?;
    let listener = TcpListener::bind(config.addr)
        .await
        .with_context(|| format!("binding {}", config.addr))?;
    let addr = listener.local_addr()?;
    tracing::info!(%addr, data_dir = %config.data_dir.display(), start_id, "ciqld serving");
    // The first line on stdout is the contract with scripts and tests that pass port 0.
    println!("ciqld: listening on {addr}");
    std::io::stdout().flush()?;

    let ctx = Context { store: store.clone(), started };
    api::run(listener, ctx, shutdown_signal()?).await?;
    store.close().await;
    tracing::info!("ciqld stopped");
    Ok(())
}

/// Completes on the first SIGINT or SIGTERM.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    let mut interrupt = signal(SignalKind::interrupt())?;
    let mut terminate = signal(SignalKind::terminate())?;
    Ok(async move {
        tokio::select! {
            _ = interrupt.recv() => tracing::info!("SIGINT received"),
            _ = terminate.recv() => tracing::info!("SIGTERM received"),
        }
    })
}
