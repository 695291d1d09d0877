//! `ciql`: the thin command-line client of ciqld. It speaks gRPC only; it links neither
//! libtorch nor MuJoCo, so it builds in a minute and runs anywhere.
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

mod commands;
mod output;
mod plot;
mod ui;

use commands::datasets::{DatasetsCommand, DemosCommand, ScoreArgs, UploadArgs};
use commands::jobs::TrainArgs;
use commands::policies::{ActArgs, EvalArgs, RewardArgs};
use commands::sweeps::SweepCommand;

/// ciql talks to a ciqld server: datasets of demonstrations, confidence scores, training
/// jobs, and the policies and rewards they produce. Human-readable tables by default,
/// --json for scripts.
#[derive(Debug, Parser)]
#[command(name = "ciql", version, propagate_version = true)]
struct Cli {
    /// ciqld's address, as http://HOST:PORT (or https:// where ciqld serves TLS).
    #[arg(long, global = true, env = "CIQL_ADDR", default_value = "http://127.0.0.1:50051")]
    addr: String,

    /// Bearer token, when ciqld requires one (sent on every call except health).
    #[arg(long, global = true, env = "CIQL_TOKEN", hide_env_values = true)]
    token: Option<String>,

    /// PEM certificate to trust for https:// (e.g. ciqld's self-signed one); default: the
    /// web's public roots.
    #[arg(long, global = true, env = "CIQL_CA_CERT")]
    ca_cert: Option<PathBuf>,

    /// Print JSON for scripts instead of human-readable text.
    #[arg(long, global = true)]
    json: bool,

    /// A W3C trace context (00-TRACE_ID-SPAN_ID-FLAGS) sent as `traceparent` on every call,
    /// so that ciqld's spans (traces on) join the caller's trace, a job's training included.
    #[arg(long, global = true, env = "TRACEPARENT", value_parser = commands::parse_traceparent)]
    traceparent: Option<String>,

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
    /// Upload demonstrations: robosuite or robomimic HDF5 files (the layout is detected),
    /// one dataset per file, with a progress bar.
    Upload(UploadArgs),
    /// Datasets: list, show, delete, combine.
    #[command(subcommand)]
    Datasets(DatasetsCommand),
    /// Score every transition's confidence by the noise angle; --plot writes PNGs of the
    /// histogram and of the trajectories coloured by confidence.
    Score(ScoreArgs),
    /// Queue training jobs (one per seed); --watch follows the first to its end.
    Train(Box<TrainArgs>),
    /// List jobs, newest first.
    Jobs {
        /// Only jobs in this state: queued, running, succeeded, failed, cancelled.
        #[arg(long)]
        state: Vec<String>,
        /// Only jobs of this algorithm.
        #[arg(long)]
        algorithm: Option<String>,
        /// Only jobs training on this dataset id.
        #[arg(long)]
        dataset: Option<i64>,
        /// At most this many.
        #[arg(long, default_value_t = 50)]
        limit: u32,
        /// Only these jobs (comma-separated ids), in this order: e.g. two settings on one
        /// seed side by side in --plot.
        #[arg(long, value_delimiter = ',')]
        ids: Vec<i64>,
        /// Draw the listed jobs' learning curves into this PNG (at most 12 jobs): critic and
        /// actor losses, the diagnostics (Q and the implied reward on the expert and agent
        /// halves, the policy's log std, gradient norms) and success against updates, one
        /// colour per job.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Show one job; --plot draws its learning curves.
    Job {
        id: i64,
        /// Draw the job's learning curves into this PNG: critic and actor losses, the terms
        /// of the critic's objective, the diagnostics (Q and the implied reward on the expert
        /// and agent halves, the policy's log std, gradient norms), screening and re-test
        /// success with 95% intervals.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Follow a job: a live progress bar with the losses and the last success rate, until it
    /// ends. Ctrl-C detaches; the job keeps running.
    Watch { id: i64 },
    /// Cancel a job: a queued one at once, a running one at its next update.
    Cancel { id: i64 },
    /// Put a job on hold: a queued one is not started; a running one stops at its next
    /// update with its whole run saved. It waits in the queue until released.
    Hold { id: i64 },
    /// Release a held job: back in the queue, it resumes from its saved run.
    Release { id: i64 },
    /// List trained policies with their checkpoints and metrics (`ciql policies export`
    /// writes one as files that run without ciqld).
    #[command(args_conflicts_with_subcommands = true)]
    Policies {
        /// Only the policy of this job.
        #[arg(long)]
        job: Option<i64>,
        #[command(subcommand)]
        command: Option<PoliciesCommand>,
    },
    /// Actions of a policy for observations given on the command line or in a file.
    Act(ActArgs),
    /// Recover rewards with a policy's critic over a dataset: each trajectory's return, and
    /// the Pearson correlation of return with length; --plot draws them.
    Reward(RewardArgs),
    /// Evaluate a policy in the simulation (deterministic actions).
    Eval(EvalArgs),
    /// Demonstrations made on the server.
    #[command(subcommand)]
    Demos(DemosCommand),
    /// Sweeps: grids of jobs over algorithms, datasets, noise angles and seeds, and their
    /// reports.
    #[command(subcommand)]
    Sweep(SweepCommand),
    /// Serve a web dashboard of this ciqld on --listen (default 127.0.0.1:8080): jobs live,
    /// learning curves, videos, datasets with their confidence, sweeps' Table I, policies.
    /// Each browser logs in with ciqld's token (or sends it as a bearer header).
    Ui(ui::UiArgs),
}

#[derive(Debug, clap::Subcommand)]
pub enum PoliciesCommand {
    /// Export a policy's checkpoint into a new folder: the actor as ONNX (actor.onnx:
    /// observation in, the deterministic action out, as Act answers; actor_sampled.onnx with
    /// a noise input), with --reward the critic (critic.onnx: Q(s, a)), the same weights as
    /// safetensors, and policy.json (the spaces, the settings, every file's sha256).
    Export(commands::policies::ExportArgs),
}

/// How a command connects: shared by every command module.
pub struct Conn {
    pub channel: Channel,
    pub token: Option<String>,
    pub json: bool,
    pub addr: String,
    /// Sent as `traceparent` on every call (`--traceparent`).
    pub traceparent: Option<String>,
}

fn main() -> ExitCode {
    // Like every Unix tool, end quietly when the reader of our output goes away
    // (`ciql jobs | head`) instead of failing on the broken pipe. Rust ignores SIGPIPE.
    // SAFETY: restoring the default disposition of one signal, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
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
            eprintln!("ciql: {}", commands::describe(&e));
            ExitCode::FAILURE
        }
    }
}

fn endpoint(cli: &Cli) -> anyhow::Result<Endpoint> {
    let mut endpoint = Endpoint::from_shared(cli.addr.clone())
        .with_context(|| format!("--addr {:?} is not a valid URI", cli.addr))?
        .connect_timeout(std::time::Duration::from_secs_f64(cli.connect_timeout))
        .tcp_nodelay(true);
    if cli.addr.starts_with("https://") {
        let mut tls = ClientTlsConfig::new().with_webpki_roots();
        if let Some(ca) = &cli.ca_cert {
            let pem =
                std::fs::read(ca).with_context(|| format!("reading --ca-cert {}", ca.display()))?;
            tls = tls.ca_certificate(Certificate::from_pem(pem));
        }
        endpoint = endpoint.tls_config(tls)?;
    }
    Ok(endpoint)
}

async fn connect(cli: &Cli) -> anyhow::Result<Channel> {
    let endpoint = endpoint(cli)?;
    endpoint.connect().await.with_context(|| format!("cannot connect to ciqld at {}", cli.addr))
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    if let Command::Ui(args) = &cli.command {
        if cli.token.is_some() {
            eprintln!(
                "ciql ui: --token (CIQL_TOKEN) is not used: each browser or script presents \
                 ciqld's token itself, so the dashboard never acts with one of its own"
            );
        }
        // A server outlives its clients: a browser that closes a tab (an event stream, a
        // video's range request) must cost one connection, not the process. hyper writes
        // with writev, which raises SIGPIPE where the default disposition kills.
        // SAFETY: setting one signal's disposition before the server starts.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_IGN);
        }
        // The dashboard connects when a page first asks, and again whenever ciqld comes
        // back: it outlives a restarted server.
        let channel = endpoint(&cli)?.connect_lazy();
        ui::serve(channel, cli.addr.clone(), args).await?;
        return Ok(ExitCode::SUCCESS);
    }
    let channel = connect(&cli).await?;
    let conn = Conn {
        channel,
        token: cli.token,
        json: cli.json,
        addr: cli.addr,
        traceparent: cli.traceparent,
    };
    use commands::{datasets, jobs, policies, sweeps, system, watch};
    match cli.command {
        Command::Health { service } => system::health(&conn, service).await,
        Command::Info => system::info(&conn).await,
        Command::Upload(a) => {
            datasets::upload(&conn, &a.files, a.name, &a.env, &a.description).await
        }
        Command::Datasets(DatasetsCommand::List { env }) => datasets::list(&conn, env).await,
        Command::Datasets(DatasetsCommand::Show { dataset, video, trajectories, cameras }) => {
            let replay = video.map(|dir| datasets::Replay { dir, trajectories, cameras });
            datasets::show(&conn, &dataset, replay).await
        }
        Command::Datasets(DatasetsCommand::Delete { id }) => datasets::delete(&conn, id).await,
        Command::Datasets(DatasetsCommand::Combine {
            name,
            datasets: ids,
            total,
            seed,
            description,
        }) => datasets::combine(&conn, name, ids, total, seed, description).await,
        Command::Score(a) => {
            datasets::score(
                &conn,
                a.dataset,
                a.theta_n,
                &a.confidence,
                a.plot.as_deref(),
                a.weights,
            )
            .await
        }
        Command::Demos(DemosCommand::Generate { quality, count, seed, name }) => {
            datasets::generate(&conn, quality, count, seed, name).await
        }
        Command::Train(a) => jobs::train(&conn, &a).await,
        Command::Jobs { state, algorithm, dataset, limit, ids, plot } => {
            let filter = jobs::Filter { states: state, algorithm, dataset, limit, ids };
            jobs::list(&conn, &filter, plot.as_deref()).await
        }
        Command::Job { id, plot } => jobs::show(&conn, id, plot.as_deref()).await,
        Command::Watch { id } => watch::watch(&conn, id).await,
        Command::Cancel { id } => jobs::cancel(&conn, id).await,
        Command::Hold { id } => jobs::hold(&conn, id).await,
        Command::Release { id } => jobs::release(&conn, id).await,
        Command::Policies { command: Some(PoliciesCommand::Export(a)), .. } => {
            policies::export(&conn, a).await
        }
        Command::Policies { job, command: None } => policies::list(&conn, job).await,
        Command::Act(a) => {
            policies::act(
                &conn,
                a.policy,
                a.obs.as_deref(),
                a.obs_file.as_deref(),
                a.checkpoint,
                a.sample,
            )
            .await
        }
        Command::Reward(a) => {
            policies::reward(&conn, a.policy, a.dataset, a.checkpoint, a.plot.as_deref()).await
        }
        Command::Sweep(SweepCommand::Create(a)) => sweeps::create(&conn, &a).await,
        Command::Sweep(SweepCommand::List) => sweeps::list(&conn).await,
        Command::Sweep(SweepCommand::Show { id }) => sweeps::show(&conn, id).await,
        Command::Sweep(SweepCommand::Watch { id }) => sweeps::watch(&conn, id).await,
        Command::Sweep(SweepCommand::Hold { id }) => {
            sweeps::act(&conn, id, sweeps::Action::Hold).await
        }
        Command::Sweep(SweepCommand::Release { id }) => {
            sweeps::act(&conn, id, sweeps::Action::Release).await
        }
        Command::Sweep(SweepCommand::Cancel { id }) => {
            sweeps::act(&conn, id, sweeps::Action::Cancel).await
        }
        Command::Sweep(SweepCommand::Report { ids, out }) => {
            sweeps::report(&conn, &ids, out.as_deref()).await
        }
        Command::Eval(a) => policies::eval(&conn, a).await,
        Command::Ui(_) => unreachable!("served above"),
    }
}
