//! `ciql`: the thin command-line client of ciqld. It speaks gRPC only; it links neither
//! libtorch nor MuJoCo, so it builds in a minute and runs anywhere.
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

mod commands;
mod output;
mod plot;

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
    /// List trained policies with their checkpoints and metrics.
    Policies {
        /// Only the policy of this job.
        #[arg(long)]
        job: Option<i64>,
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
}

#[derive(Debug, Args)]
struct UploadArgs {
    /// HDF5 files of demonstrations.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Dataset name (one file only); default: the file name without .hdf5 and .obs.
    #[arg(long)]
    name: Option<String>,
    /// The environment they were recorded in.
    #[arg(long, default_value = "iiwa-lift-v1")]
    env: String,
    #[arg(long, default_value = "")]
    description: String,
}

#[derive(Debug, Subcommand)]
enum DatasetsCommand {
    /// Every dataset (of --env, when given).
    List {
        #[arg(long)]
        env: Option<String>,
    },
    /// One dataset by id or name, with its length histogram.
    Show {
        dataset: String,
        /// Replay trajectories in the simulator into this folder, one video each, with each
        /// transition's confidence (the default noise-angle parameters) as a coloured bar.
        #[arg(long, value_name = "OUT_DIR")]
        video: Option<PathBuf>,
        /// Positions of the trajectories to replay (default the first), e.g. 0,1.
        #[arg(long, value_delimiter = ',', requires = "video")]
        trajectories: Vec<u32>,
        /// The videos' cameras (repeat for a second view): frontview (default), sideview,
        /// birdview, agentview.
        #[arg(long = "camera", value_name = "NAME", requires = "video")]
        cameras: Vec<String>,
    },
    /// Delete a dataset (refused while an unfinished job uses it).
    Delete { id: i64 },
    /// A named combination, e.g. Better-Worse-Failed(60): TOTAL trajectories split evenly.
    Combine {
        /// The new dataset's name.
        #[arg(long)]
        name: String,
        /// Dataset ids, in order.
        #[arg(required = true)]
        datasets: Vec<i64>,
        /// Trajectories in all (0: every trajectory of each).
        #[arg(long, default_value_t = 0)]
        total: u32,
        /// Sample each part's trajectories with this seed (default: the first ones).
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long, default_value = "")]
        description: String,
    },
}

#[derive(Debug, Args)]
pub struct ConfidenceArgs {
    /// Sigmoid sharpness mu; default 10.
    #[arg(long, conflicts_with = "epsilon")]
    pub mu: Option<f64>,
    /// The paper's epsilon = Sigmoid(mu / 2), in (0.5, 1).
    #[arg(long)]
    pub epsilon: Option<f64>,
    /// Actuator-stage rule: paper, distance or none.
    #[arg(long, default_value = "paper")]
    pub actuator: String,
    /// Weight of actuator-stage transitions, in [1, 2]; default 1.5.
    #[arg(long)]
    pub actuator_weight: Option<f64>,
}

#[derive(Debug, Args)]
struct ScoreArgs {
    /// Dataset id.
    dataset: i64,
    /// Noise angle theta_n, degrees, in (0, 180]; default 60.
    #[arg(long)]
    theta_n: Option<f64>,
    #[command(flatten)]
    confidence: ConfidenceArgs,
    /// Write confidence_histogram.png and confidence_trajectories.png into this folder.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print (or with --json, include) the weights of every transition.
    #[arg(long)]
    weights: bool,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// iq-learn, iq-learn-filter, ciql-e or ciql-a.
    #[arg(long)]
    pub algorithm: String,
    /// Dataset ids, concatenated in order.
    #[arg(long = "dataset", required = true)]
    pub datasets: Vec<i64>,
    /// Job name; default: the algorithm (with -sSEED for several seeds).
    #[arg(long)]
    pub name: Option<String>,
    /// Seeds, one job each (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    /// Noise angle theta_n, degrees, in (0, 180]; default 60.
    #[arg(long)]
    pub theta_n: Option<f64>,
    #[command(flatten)]
    pub settings: SettingsArgs,
    /// Follow the (first) job to its end.
    #[arg(long)]
    pub watch: bool,
}

/// Training settings shared by `train` and `sweep create`; unset ones take the preset's.
#[derive(Debug, Args)]
pub struct SettingsArgs {
    /// The environment; default: the datasets'.
    #[arg(long)]
    pub env: Option<String>,
    /// default (batch 256, lr 3e-5 falling linearly to 3e-6 over the run, alpha 1e-3), paper (all the authors' run settings: batch
    /// 1024, lr 5e-6, 500 000 updates, re-test on 10 test seeds) or iq-learn (IQ-Learn's
    /// MuJoCo settings: critic lr 3e-4, actor lr 3e-5, alpha 1e-2).
    #[arg(long, default_value = "default")]
    pub preset: String,
    /// Updates (the budget).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Expert and agent batch size each.
    #[arg(long)]
    pub batch: Option<u32>,
    /// Hidden layer widths, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub hidden: Vec<u32>,
    #[arg(long)]
    pub critic_lr: Option<f64>,
    #[arg(long)]
    pub actor_lr: Option<f64>,
    /// Two Q networks, V(s) and V(s') from their minimum (default: one, as the paper).
    #[arg(long)]
    pub twin_critic: bool,
    /// The entropy temperature alpha_ent.
    #[arg(long)]
    pub alpha_ent: Option<f64>,
    /// The rate of a Polyak-averaged copy of the actor (0: none); with it, screening, the
    /// re-test and serving act with the average.
    #[arg(long)]
    pub actor_polyak: Option<f64>,
    /// The actor steps once every N critic updates (default 1).
    #[arg(long)]
    pub actor_every: Option<u32>,
    /// beta of a confidence-weighted behaviour-cloning term on the actor (TD3+BC's form).
    #[arg(long)]
    pub bc_weight: Option<f64>,
    /// lambda of a gradient penalty on the critic between expert and agent samples.
    #[arg(long)]
    pub grad_penalty: Option<f64>,
    /// Weight of a chi-square term at the current policy's actions.
    #[arg(long)]
    pub policy_chi2: Option<f64>,
    /// Bound Q to +-1/(1-gamma): Q = B tanh(q / B).
    #[arg(long)]
    pub bounded_q: bool,
    /// Normalise observations by the expert set's mean and std (stored with checkpoints).
    #[arg(long)]
    pub obs_norm: bool,
    /// Both learning rates fall linearly to this fraction of theirs (1: constant; default 0.1)
    /// by update --lr-decay-updates.
    #[arg(long)]
    pub lr_end_factor: Option<f64>,
    /// The update by which the rates reach --lr-end-factor and stay there, or the last where
    /// the run is shorter (0: the last update; default preset 60000, the others 0).
    #[arg(long)]
    pub lr_decay_updates: Option<u64>,
    /// Environment steps before the first update.
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Who takes the warm-up steps: initial (the untrained policy; default) or random.
    #[arg(long)]
    pub warmup_policy: Option<String>,
    /// Draw agent batches with replacement (default: without, as the authors' runs).
    #[arg(long)]
    pub agent_batches_with_replacement: bool,
    /// Initial weights: orthogonal (default) or torch-default.
    #[arg(long)]
    pub init: Option<String>,
    /// CIQL-E's chi-square term: squared (default, the authors' code) or linear (Eq. 9).
    #[arg(long)]
    pub ciqle_chi2: Option<String>,
    /// IQ-Learn(filter): authors (default: lambda 1, weights 0 / 1 / actuator) or binary.
    #[arg(long)]
    pub filter: Option<String>,
    /// Screen every N updates (default 1000; 0: never): a 10-episode evaluation that ranks
    /// checkpoints for the re-test.
    #[arg(long)]
    pub screen_every: Option<u64>,
    /// Screening episodes (default 10).
    #[arg(long)]
    pub screen_episodes: Option<u32>,
    /// Screening episode length (default 200).
    #[arg(long)]
    pub screen_horizon: Option<u32>,
    /// Screened checkpoints kept for the re-test (default 5).
    #[arg(long)]
    pub keep_top: Option<u32>,
    /// Stop the updates once N have passed without a better screening (by lift, then
    /// grasp), then re-test as at the end of the budget (default 0: run every update).
    #[arg(long)]
    pub patience: Option<u64>,
    /// Re-test episodes per test seed at the end (default 100; 0: no re-test).
    #[arg(long)]
    pub test_episodes: Option<u32>,
    /// Test seeds of the re-test (default 2; the paper: 10).
    #[arg(long)]
    pub test_seeds: Option<u32>,
    /// Re-test episode length (default 500).
    #[arg(long)]
    pub test_horizon: Option<u32>,
    /// Save the whole run every N updates (for resuming after a restart).
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// A progress event every N updates.
    #[arg(long)]
    pub report_every: Option<u64>,
    /// The update's matmuls: auto (bf16 where the server's CPU has AMX-BF16 or AVX512-BF16),
    /// fp32 or bf16.
    #[arg(long)]
    pub precision: Option<String>,
    /// Step the environment after each update instead of beside it.
    #[arg(long)]
    pub no_overlap: bool,
    #[command(flatten)]
    pub confidence: ConfidenceArgs,
    /// cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

#[derive(Debug, Subcommand)]
enum SweepCommand {
    /// A grid of jobs: algorithms x datasets x noise angles x seeds.
    Create(Box<SweepArgs>),
    /// Every sweep, newest first.
    List,
    /// One sweep and its jobs.
    Show { id: i64 },
    /// Follow a sweep until every job has ended (Ctrl-C detaches).
    Watch { id: i64 },
    /// Put every job of the sweep that has not ended on hold: queued ones wait, running ones
    /// stop at their next update with their run saved (`ciql hold` for each).
    Hold { id: i64 },
    /// Release the sweep's held jobs: each resumes from its saved run.
    Release { id: i64 },
    /// Cancel every job of the sweep that has not ended.
    Cancel { id: i64 },
    /// The paper's reports over the sweep: Table I, success against theta_n, alignment,
    /// completion time and table touches; writes report.md and the figures into --out.
    /// Several sweeps run with the same settings (a study extended by later sweeps with more
    /// seeds, datasets or learners) report as one: `ciql sweep report 2 3 5`.
    Report {
        /// One or more sweeps (at most 20) whose jobs ran alike; no cell may be in two of
        /// them, except as a failed or cancelled job.
        #[arg(required = true)]
        ids: Vec<i64>,
        /// Folder for report.md, success_vs_theta.png and alignment.png.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Args)]
pub struct SweepArgs {
    #[arg(long)]
    pub name: String,
    /// Algorithms, comma-separated.
    #[arg(long = "algorithms", value_delimiter = ',', required = true)]
    pub algorithms: Vec<String>,
    /// Dataset (or combination) ids, comma-separated: one job each.
    #[arg(long = "datasets", value_delimiter = ',', required = true)]
    pub datasets: Vec<i64>,
    /// Noise angles in degrees, comma-separated; default 60.
    #[arg(long = "theta-n", value_delimiter = ',')]
    pub theta_n: Vec<f64>,
    /// Seeds, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    #[command(flatten)]
    pub settings: SettingsArgs,
    /// Follow the sweep to its end.
    #[arg(long)]
    pub watch: bool,
}

#[derive(Debug, Args)]
struct ActArgs {
    /// Policy id.
    policy: i64,
    /// One observation: comma-separated numbers.
    #[arg(long, conflicts_with = "obs_file", required_unless_present = "obs_file")]
    obs: Option<String>,
    /// Observations, one per line (numbers separated by commas or spaces), or a JSON array.
    #[arg(long)]
    obs_file: Option<PathBuf>,
    /// best (default) or last.
    #[arg(long, default_value = "")]
    checkpoint: String,
    /// Sample from the policy instead of taking its mean.
    #[arg(long)]
    sample: bool,
}

#[derive(Debug, Args)]
struct RewardArgs {
    /// Policy id.
    policy: i64,
    /// Dataset id whose trajectories get their rewards recovered.
    #[arg(long)]
    dataset: i64,
    #[arg(long, default_value = "")]
    checkpoint: String,
    /// Write return against trajectory length (the paper's alignment figure) to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// Policy id.
    policy: i64,
    #[arg(long, default_value_t = 10)]
    episodes: u32,
    /// First episode seed; default 2^40 (the screening episodes of training; 2000000.. are held out).
    #[arg(long)]
    seed: Option<u64>,
    /// Actions per episode; default the env's horizon.
    #[arg(long, default_value_t = 0)]
    horizon: u32,
    #[arg(long, default_value = "")]
    checkpoint: String,
    /// Also record a video of each episode (at most 20) into this folder: the server
    /// renders them (H.264 MP4, each frame captioned with the step, the shaped reward, grasp
    /// and lift) and streams them here.
    #[arg(long, value_name = "OUT_DIR")]
    video: Option<PathBuf>,
    /// The videos' cameras, side by side (repeat for a second view): frontview (default),
    /// sideview, birdview, agentview.
    #[arg(long = "camera", value_name = "NAME")]
    cameras: Vec<String>,
}

#[derive(Debug, Subcommand)]
enum DemosCommand {
    /// Run the scripted imperfect demonstrator on the server and store its trajectories
    /// (with ground-truth labels) as a dataset.
    Generate {
        /// better (100-150 actions), worse (200-400) or failed (500, never lifts).
        #[arg(long)]
        quality: String,
        #[arg(long, default_value_t = 30)]
        count: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Dataset name; default QUALITY-COUNT-sSEED.
        #[arg(long)]
        name: Option<String>,
    },
}

/// How a command connects: shared by every command module.
pub struct Conn {
    pub channel: Channel,
    pub token: Option<String>,
    pub json: bool,
    pub addr: String,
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

async fn connect(cli: &Cli) -> anyhow::Result<Channel> {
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
    endpoint.connect().await.with_context(|| format!("cannot connect to ciqld at {}", cli.addr))
}

async fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let channel = connect(&cli).await?;
    let conn = Conn { channel, token: cli.token, json: cli.json, addr: cli.addr };
    use commands::{datasets, jobs, policies, sweeps, system};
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
        Command::Watch { id } => jobs::watch(&conn, id).await,
        Command::Cancel { id } => jobs::cancel(&conn, id).await,
        Command::Hold { id } => jobs::hold(&conn, id).await,
        Command::Release { id } => jobs::release(&conn, id).await,
        Command::Policies { job } => policies::list(&conn, job).await,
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
    }
}
