//! `ciqld`: the ciql server binary. Parses the command line and hands over to the library
//! ([`ciql_server::cli`]).
use clap::Parser as _;

fn main() -> anyhow::Result<()> {
    ciql_server::learn::memory::keep_freed_tensor_memory();
    // Logging (and, for serve and worker, trace export) is set up by `run`, inside the
    // runtime it serves on.
    ciql_server::cli::Cli::parse().run()
}
