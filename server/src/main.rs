//! `ciqld`: the ciql server binary. Parses the command line and hands over to the library
//! ([`ciql_server::cli`]).
use clap::Parser as _;

fn main() -> anyhow::Result<()> {
    ciql_server::learn::memory::keep_freed_tensor_memory();
    let cli = ciql_server::cli::Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("CIQL_LOG")
                .unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    cli.run()
}
