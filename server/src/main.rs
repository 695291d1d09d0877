//! `ciqld`: the ciql server binary. Parses the command line and hands over to the library.
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use tokio::net::TcpListener;
use tokio::signal::unix::{SignalKind, signal};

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
    /// Checks and measures the simulation environments.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Trains one policy offline from files (no server): for experiments and benchmarks.
    Train(TrainArgs),
    /// Evaluates a saved checkpoint offline (a training's DIR/best or DIR/last): grasp and
    /// lift success over episodes with deterministic actions, mean length, table touches.
    Eval {
        /// The checkpoint folder (manifest.json and the safetensors weights).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Episodes.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Seed of the first episode; training screens on 2^40.. and re-tests on 2^41.., so the
        /// default is a held-out set.
        #[arg(long, default_value_t = 2_000_000)]
        seed: u64,
        /// Episode length.
        #[arg(long, default_value_t = 500)]
        horizon: usize,
        /// cpu, or cuda on a GPU host.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Threads stepping the episodes' environments (16 episodes at a time, one batched
        /// actor forward per step on one libtorch thread); 0: one per core.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Demonstrations: the scripted demonstrator.
    #[command(subcommand)]
    Demos(DemosCommand),
    /// Benchmarks that print figures (speed targets are measured here, not in tests).
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
enum EnvCommand {
    /// Compares the environment with recorded robosuite demonstrations: observations
    /// recomputed from each recorded MuJoCo state, and the end effector when the recorded
    /// actions are replayed open loop from the first state (error after 5, 20, 50 actions).
    Parity {
        /// The demonstrations' observations (robosuite HDF5, 50-number states).
        #[arg(long)]
        obs: PathBuf,
        /// The same demonstrations' MuJoCo states (robosuite HDF5, [time, qpos, qvel]).
        #[arg(long)]
        sim: PathBuf,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// iq-learn, iq-learn-filter, ciql-e or ciql-a.
    #[arg(long)]
    algorithm: String,
    /// Demonstrations: robosuite HDF5 files of 50-number observations (repeat the flag).
    #[arg(long = "demos", required = true)]
    demos: Vec<PathBuf>,
    /// Environment the policy trains and is evaluated in.
    #[arg(long, default_value = "iiwa-lift-v1")]
    env: String,
    /// Updates (the budget).
    #[arg(long, default_value_t = 50_000)]
    updates: usize,
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// cpu, or cuda on a GPU host.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// default (batch 256, lr 3e-5, alpha 1e-3), paper (all the authors' run settings: batch
    /// 1024, lr 5e-6, alpha 1e-3, re-test on 10 test seeds) or iq-learn (IQ-Learn's MuJoCo
    /// settings: batch 256, critic lr 3e-4, actor lr 3e-5, alpha 1e-2).
    #[arg(long, default_value = "default")]
    preset: String,
    /// Noise angle theta_n, degrees.
    #[arg(long, default_value_t = 60.0)]
    theta_n: f64,
    /// Override the preset's batch size (expert and agent each).
    #[arg(long)]
    batch: Option<usize>,
    /// Override the preset's critic learning rate.
    #[arg(long)]
    critic_lr: Option<f64>,
    /// Override the preset's actor learning rate.
    #[arg(long)]
    actor_lr: Option<f64>,
    /// Override the preset's entropy temperature alpha_ent.
    #[arg(long)]
    alpha_ent: Option<f64>,
    /// Two Q networks, their minimum used (default: one, as the paper).
    #[arg(long)]
    twin_critic: bool,
    /// Both learning rates fall linearly to this fraction of the preset's by the last update
    /// (1: constant).
    #[arg(long, default_value_t = 1.0)]
    lr_end_factor: f64,
    /// Environment steps before the first update.
    #[arg(long, default_value_t = 2000)]
    warmup: usize,
    /// Who takes the warm-up steps: initial (the untrained policy, the authors' runs) or
    /// random (uniform actions).
    #[arg(long, default_value = "initial")]
    warmup_policy: String,
    /// Draw agent batches with replacement (default: without, the authors' runs).
    #[arg(long)]
    agent_batches_with_replacement: bool,
    /// Initial weights: orthogonal (zero biases, the authors' runs) or torch-default.
    #[arg(long, default_value = "orthogonal")]
    init: String,
    /// CIQL-E's (and IQ-Learn(filter)'s) chi-square term: squared (the authors' code) or
    /// linear (Eq. 9 as printed).
    #[arg(long, default_value = "squared")]
    ciqle_chi2: String,
    /// IQ-Learn(filter)'s form: authors (lambda 1, weights 0 / 1 / actuator) or binary.
    #[arg(long, default_value = "authors")]
    filter: String,
    /// The update's matmuls: auto (bf16 where the CPU has AMX-BF16 or AVX512-BF16), fp32 or
    /// bf16.
    #[arg(long, default_value = "auto")]
    precision: String,
    /// Step the environment after each update instead of beside it.
    #[arg(long)]
    no_overlap: bool,
    /// Screen every N updates (0: never): a cheap evaluation (lift criterion) that ranks
    /// checkpoints.
    #[arg(long, default_value_t = 1000)]
    screen_every: u64,
    /// Screening episodes.
    #[arg(long, default_value_t = 10)]
    screen_episodes: u32,
    /// Screening episode length.
    #[arg(long, default_value_t = 200)]
    screen_horizon: u32,
    /// Screened checkpoints kept, by score, for the re-test.
    #[arg(long, default_value_t = 5)]
    keep_top: u32,
    /// Re-test episodes per test seed at the end (0: no re-test).
    #[arg(long, default_value_t = 100)]
    test_episodes: u32,
    /// Test seeds of the re-test (the paper: 10).
    #[arg(long, default_value_t = 2)]
    test_seeds: u32,
    /// Re-test episode length.
    #[arg(long, default_value_t = 500)]
    test_horizon: u32,
    /// Cores the run may use (libtorch's threads for the updates, one fewer with the
    /// environment beside them; evaluations step over all); 0: all.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Output folder: best/ and last/ checkpoints, resume/ (the whole run), metrics.jsonl,
    /// summary.json.
    #[arg(long)]
    out: PathBuf,
    /// Save the whole run every N updates.
    #[arg(long, default_value_t = 10_000)]
    checkpoint_every: usize,
    /// Continue the run saved in OUT/resume exactly where it stopped (same settings).
    #[arg(long)]
    resume: bool,
}

#[derive(Debug, Subcommand)]
enum DemosCommand {
    /// Runs the scripted imperfect demonstrator on iiwa-lift-v1 and writes the trajectories
    /// in robosuite's HDF5 layout: OUT/QUALITY_COUNT.obs.hdf5 and .sim.hdf5, with a
    /// ground-truth label per transition (dataset `labels`: 1 purposeful, 0 noise).
    Generate {
        /// better (100-150 actions), worse (200-400, detours and hesitations) or failed
        /// (500, never lifts).
        #[arg(long)]
        quality: String,
        /// Number of trajectories.
        #[arg(long, default_value_t = 30)]
        count: usize,
        /// First episode seed; trajectory i uses seed + i.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output folder (created when missing).
        #[arg(long)]
        out: PathBuf,
        /// Print a JSON summary.
        #[arg(long)]
        json: bool,
    },
    /// Prints one transition of a robosuite HDF5 file as JSON: the observation, the action,
    /// the reward and the next observation (e.g. to query a policy with `ciql act`).
    Inspect {
        /// A robosuite HDF5 file.
        #[arg(long)]
        demos: PathBuf,
        /// Which demonstration, counting from 0 in the file's order.
        #[arg(long, default_value_t = 0)]
        demo: usize,
        /// Which transition of it, counting from 0.
        #[arg(long, default_value_t = 0)]
        step: usize,
    },
    /// Scores every transition's confidence by the noise angle and prints the summary
    /// (alpha, noise fraction, histogram, and ROC AUC against the files' labels if any).
    Score(ScoreArgs),
}

#[derive(Debug, clap::Args)]
struct ScoreArgs {
    /// robosuite HDF5 files of 50-number observations (repeat the flag).
    #[arg(long = "demos", required = true)]
    demos: Vec<PathBuf>,
    /// The environment whose spec names the end-effector and target slices.
    #[arg(long, default_value = "iiwa-lift-v1")]
    env: String,
    /// Noise angle theta_n, degrees, in (0, 180].
    #[arg(long, default_value_t = 60.0)]
    theta_n: f64,
    /// Sigmoid sharpness mu.
    #[arg(long, default_value_t = 10.0)]
    mu: f64,
    /// Actuator-stage rule: paper (reward >= 0.45 -> 1.5, 0.40..0.45 -> 1.0) or none.
    #[arg(long, default_value = "paper")]
    actuator: String,
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Environment steps per second with random actions: one environment, then THREADS
    /// environments stepping in parallel over one compiled model.
    Env {
        /// The environment.
        #[arg(long, default_value = "iiwa-lift-v1")]
        env: String,
        /// Instead of the scene composed from the installed assets, the one recorded in the
        /// first demo of this robosuite HDF5 file (its model_file).
        #[arg(long)]
        scene_from: Option<PathBuf>,
        /// Actions per measurement.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// Parallel environments; default: one per core.
        #[arg(long)]
        threads: Option<usize>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Updates per second of one full CIQL-A update (critic, actor, target) on random
    /// batches of the Lift sizes (50 observations, 7 actions).
    Update {
        /// Expert and agent batch size each.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Width of the two hidden layers.
        #[arg(long, default_value_t = 256)]
        hidden: i64,
        /// libtorch threads; 0 keeps libtorch's default.
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Updates timed (after 20 of warm-up).
        #[arg(long, default_value_t = 300)]
        updates: usize,
        /// The update's matmuls: auto (bf16 where the CPU has AMX-BF16 or AVX512-BF16), fp32
        /// or bf16.
        #[arg(long, default_value = "auto")]
        precision: String,
        /// cpu, or cuda on a GPU host.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A real training run (CIQL-A, default settings, the final 10-episode evaluation) on
    /// FILE: updates, environment steps and evaluation episodes per second.
    Train {
        /// Demonstrations: robosuite HDF5 files (repeat the flag).
        #[arg(long = "demos", required = true)]
        demos: Vec<PathBuf>,
        /// The environment.
        #[arg(long, default_value = "iiwa-lift-v1")]
        env: String,
        #[arg(long, default_value_t = 3000)]
        updates: usize,
        /// auto, fp32 or bf16.
        #[arg(long, default_value = "auto")]
        precision: String,
        /// Step the environment after each update instead of beside it.
        #[arg(long)]
        no_overlap: bool,
        /// Cores the run may use; 0: all.
        #[arg(long, default_value_t = 0)]
        threads: usize,
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// A real ciqld on loopback with one policy: Act latency at batch 1 (p50, p99), then
    /// actions per second with CALLERS concurrent callers.
    Serve {
        /// Concurrent callers of the throughput run.
        #[arg(long, default_value_t = 32)]
        callers: usize,
        /// HTTP/2 connections the callers share.
        #[arg(long, default_value_t = 4)]
        connections: usize,
        /// Calls timed one at a time for the latency figures (after 200 of warm-up).
        #[arg(long, default_value_t = 3000)]
        latency_calls: usize,
        /// Seconds of the throughput run.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// Hidden width of the freshly initialised policy.
        #[arg(long, default_value_t = 256)]
        hidden: i64,
        /// A trained checkpoint folder (best/ or last/ of a job) instead.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> anyhow::Result<()> {
    ciql_server::learn::memory::keep_freed_tensor_memory();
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
            let served = runtime.block_on(serve(config));
            // Blocking work still running now (a parse or an evaluation that has not yet
            // seen its cancellation) must not hold the process: jobs have saved by now.
            runtime.shutdown_timeout(std::time::Duration::from_secs(2));
            served
        }
        Command::Env(EnvCommand::Parity { obs, sim, json }) => env_parity(&obs, &sim, json),
        Command::Train(args) => train(&args),
        Command::Eval { checkpoint, episodes, seed, horizon, device, threads, json } => {
            // The episodes' environments step over `threads` threads; the batched actor
            // forward is small enough for one libtorch thread.
            tch::set_num_threads(1);
            eval(
                &checkpoint,
                episodes,
                seed,
                horizon,
                &device,
                if threads > 0 { threads } else { cores() },
                json,
            )
        }
        Command::Demos(DemosCommand::Score(args)) => score(&args),
        Command::Demos(DemosCommand::Inspect { demos, demo, step }) => inspect(&demos, demo, step),
        Command::Demos(DemosCommand::Generate { quality, count, seed, out, json }) => {
            demos_generate(&quality, count, seed, &out, json)
        }
        Command::Bench(BenchCommand::Update {
            batch,
            hidden,
            threads,
            updates,
            precision,
            device,
            json,
        }) => {
            let precision = ciql_server::learn::precision::PrecisionSetting::parse(&precision)?;
            let report = ciql_server::learn::bench::run(
                batch,
                hidden,
                threads,
                updates,
                precision,
                parse_device(&device)?,
            )?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "CIQL-A update, batch {batch}+{batch}, hidden {hidden}, {} threads, {}: {:.1} updates/s",
                    report.threads, report.precision, report.updates_per_sec
                );
            }
            Ok(())
        }
        Command::Bench(BenchCommand::Train {
            demos,
            env,
            updates,
            precision,
            no_overlap,
            threads,
            device,
            json,
        }) => {
            let precision = ciql_server::learn::precision::PrecisionSetting::parse(&precision)?;
            let demos = read_demos(&demos)?;
            let compiled = ciql_server::sim::registry::CompiledEnv::build(
                &env,
                0,
                &ciql_server::sim::scene::assets_dir(),
            )?;
            let threads = if threads > 0 { threads } else { cores() };
            let report = ciql_server::learn::bench::train(
                &compiled,
                &demos,
                updates,
                precision,
                !no_overlap,
                threads,
                parse_device(&device)?,
            )?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "training loop, {updates} updates, {}, overlap {}, {} cores: {:.1} updates/s, {:.1} env steps/s, {:.2} evaluation episodes/s",
                    report.precision,
                    report.overlap,
                    report.threads,
                    report.updates_per_sec,
                    report.env_steps_per_sec,
                    report.eval_episodes_per_sec
                );
            }
            Ok(())
        }
        Command::Bench(BenchCommand::Serve {
            callers,
            connections,
            latency_calls,
            seconds,
            hidden,
            checkpoint,
            json,
        }) => {
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            let bench = ciql_server::api::bench::ServeBench {
                callers,
                connections,
                latency_calls,
                seconds,
                hidden,
                checkpoint,
            };
            let report = runtime.block_on(ciql_server::api::bench::run(bench))?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "act at batch 1: p50 {:.0} us, p99 {:.0} us; {} callers on {} connections: {:.0} actions/s ({})",
                    report.p50_us,
                    report.p99_us,
                    report.callers,
                    report.connections,
                    report.throughput_per_sec,
                    report.policy
                );
            }
            Ok(())
        }
        Command::Bench(BenchCommand::Env { env, scene_from, steps, threads, json }) => {
            bench_env(&env, scene_from.as_deref(), steps, threads, json)
        }
    }
}

/// Every demonstration of the given robosuite HDF5 files, in order.
/// The cores this process may use.
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn read_demos(
    paths: &[PathBuf],
) -> anyhow::Result<Vec<ciql_server::demos::robosuite_hdf5::RecordedDemo>> {
    let mut demos = Vec::new();
    for path in paths {
        demos.extend(ciql_server::demos::robosuite_hdf5::read(path)?.demos);
    }
    Ok(demos)
}

fn inspect(path: &std::path::Path, demo: usize, step: usize) -> anyhow::Result<()> {
    let file = ciql_server::demos::robosuite_hdf5::read(path)?;
    let n = file.demos.len();
    let d = file
        .demos
        .get(demo)
        .with_context(|| format!("--demo {demo}: {} holds {n} demonstrations", path.display()))?;
    anyhow::ensure!(step < d.len(), "--step {step}: {} has {} transitions", d.name, d.len());
    let row = |v: &[f64]| v[step * d.state_dim..(step + 1) * d.state_dim].to_vec();
    let json = serde_json::json!({
        "name": d.name,
        "length": d.len(),
        "step": step,
        "observation": row(&d.states),
        "action": d.actions[step],
        "reward": d.rewards.get(step),
        "next_observation": row(&d.next_states),
        "label": d.labels.as_ref().map(|l| l[step]),
    });
    println!("{json}");
    Ok(())
}

fn score(args: &ScoreArgs) -> anyhow::Result<()> {
    use ciql_server::learn::confidence::{self, ActuatorRule, ConfidenceParams};
    let actuator = match args.actuator.as_str() {
        "paper" => ActuatorRule::PAPER_LIFT,
        "none" => ActuatorRule::None,
        other => anyhow::bail!("--actuator {other:?}: expected paper or none"),
    };
    let params = ConfidenceParams { theta_n_deg: args.theta_n, mu: args.mu, actuator };
    let spec = ciql_server::sim::registry::spec(&args.env)?;
    let demos = read_demos(&args.demos)?;
    let weights = confidence::score_demos(&demos, &spec, &params)?;
    let flat: Vec<f64> = weights.iter().flatten().copied().collect();
    let labels: Option<Vec<bool>> =
        demos.iter().map(|d| d.labels.clone()).collect::<Option<Vec<_>>>().map(|l| l.concat());
    let summary = confidence::summarise(&flat, labels.as_deref());
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

fn train(args: &TrainArgs) -> anyhow::Result<()> {
    use ciql_server::learn::{
        confidence::ConfidenceParams, objectives::Algorithm, train as learn_train,
    };
    use ciql_server::sim::{registry::CompiledEnv, scene};
    let algorithm = Algorithm::parse(&args.algorithm)?;
    let device = parse_device(&args.device)?;
    // The flags as a job's settings: one mapping (and one set of checks) for both.
    let settings = ciql_proto::v1::TrainSettings {
        preset: args.preset.clone(),
        updates: Some(args.updates as u64),
        batch: args.batch.map(|b| u32::try_from(b).unwrap_or(u32::MAX)),
        critic_lr: args.critic_lr,
        actor_lr: args.actor_lr,
        alpha_ent: args.alpha_ent,
        twin_critic: args.twin_critic.then_some(true),
        warmup_steps: Some(args.warmup as u64),
        warmup_policy: args.warmup_policy.clone(),
        distinct_agent_batches: Some(!args.agent_batches_with_replacement),
        init: args.init.clone(),
        ciqle_chi2: args.ciqle_chi2.clone(),
        filter: args.filter.clone(),
        screen_every: Some(args.screen_every),
        screen_episodes: Some(args.screen_episodes),
        screen_horizon: Some(args.screen_horizon),
        keep_top: Some(args.keep_top),
        test_episodes: Some(args.test_episodes),
        test_seeds: Some(args.test_seeds),
        test_horizon: Some(args.test_horizon),
        checkpoint_every: Some(args.checkpoint_every as u64),
        lr_end_factor: Some(args.lr_end_factor),
        precision: args.precision.clone(),
        overlap: Some(!args.no_overlap),
        ..Default::default()
    };
    let confidence = ConfidenceParams { theta_n_deg: args.theta_n, ..ConfidenceParams::default() };
    let (config, _) = api::convert::train_config(algorithm, &settings, confidence, args.seed)?;
    let demos = read_demos(&args.demos)?;
    let compiled = CompiledEnv::build(&args.env, args.seed, &scene::assets_dir())?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut metrics_log = std::io::BufWriter::new(
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(args.out.join("metrics.jsonl"))?,
    );
    let started = Instant::now();
    let threads = if args.threads > 0 { args.threads } else { cores() };
    eprintln!(
        "{}: updates in {} on {} libtorch thread(s), the environment {}",
        algorithm.name(),
        config.resolved_precision(device).name(),
        config.update_threads(threads),
        if config.overlap { "stepping beside them" } else { "stepping between them" }
    );
    let outcome = learn_train::train(
        &compiled,
        &demos,
        &config,
        learn_train::Compute { device, threads },
        &args.out,
        args.resume,
        |progress| {
            let keep = match progress {
                learn_train::Progress::Update { step, .. } => step % 100 == 0,
                _ => true,
            };
            if keep {
                let line = serde_json::json!({ "seconds": started.elapsed().as_secs_f64(), "progress": progress });
                let _ = writeln!(metrics_log, "{line}");
            }
            match progress {
                learn_train::Progress::Screened { step, evaluation, kept } => eprintln!(
                    "{} update {step}: screening lift {}, grasp {}{}, {:.0} s",
                    algorithm.name(),
                    evaluation.describe_lift(),
                    evaluation.describe_grasp(),
                    if *kept { ", kept" } else { "" },
                    started.elapsed().as_secs_f64()
                ),
                learn_train::Progress::Tested(t) => eprintln!(
                    "{} re-test of update {}{}: grasp {}, lift {}, mean length {:.0}, {:.0} s",
                    algorithm.name(),
                    t.step,
                    if t.last { " (last)" } else { "" },
                    t.evaluation.describe_grasp(),
                    t.evaluation.describe_lift(),
                    t.evaluation.mean_episode_length,
                    started.elapsed().as_secs_f64()
                ),
                _ => {}
            }
            true
        },
    )?;
    metrics_log.flush()?;
    // The alignment report of the last policy on its own training data.
    let (last, _) = ciql_server::learn::checkpoint::load(&args.out.join("last"), device)?;
    let alignment = ciql_server::learn::reward::alignment(&last, &demos);
    let returns: Vec<_> = alignment.trajectories.iter().map(|t| serde_json::json!({ "name": t.name, "length": t.length, "return": t.discounted_return })).collect();
    let summary = serde_json::json!({
        "config": config,
        "outcome": outcome,
        "alignment": { "pearson_return_length": alignment.pearson_return_length, "trajectories": returns },
        "seconds": started.elapsed().as_secs_f64(),
        "demos": demos.len(),
    });
    std::fs::write(args.out.join("summary.json"), serde_json::to_vec_pretty(&summary)?)?;
    println!("{}", serde_json::to_string(&summary["outcome"])?);
    Ok(())
}

fn eval(
    checkpoint: &std::path::Path,
    episodes: usize,
    seed: u64,
    horizon: usize,
    device: &str,
    threads: usize,
    json: bool,
) -> anyhow::Result<()> {
    use ciql_server::learn::{checkpoint as ckpt, train as learn_train};
    use ciql_server::sim::{registry::CompiledEnv, scene};
    let (learner, manifest) = ckpt::load(checkpoint, parse_device(device)?)?;
    let compiled = CompiledEnv::build(&manifest.env.id, 0, &scene::assets_dir())?;
    let started = Instant::now();
    let e = learn_train::evaluate(&learner.policy(), &compiled, episodes, horizon, seed, threads)?;
    let seconds = started.elapsed().as_secs_f64();
    if json {
        let (grasp, lift) = (e.grasp_ci95(), e.lift_ci95());
        println!(
            "{}",
            serde_json::json!({
                "checkpoint": checkpoint, "updates": manifest.updates, "seed": seed, "episodes": e.episodes,
                "grasp_success_rate": e.grasp_success_rate, "grasp_ci95": [grasp.0, grasp.1],
                "lift_success_rate": e.lift_success_rate, "lift_ci95": [lift.0, lift.1],
                "evaluation": e, "seconds": seconds,
            })
        );
    } else {
        println!(
            "{} ({} updates), {episodes} episodes from seed {seed}: grasp {}, lift {} (95% Wilson intervals), mean length {:.0}, table touches {:.1} ({seconds:.0} s)",
            checkpoint.display(),
            manifest.updates,
            e.describe_grasp(),
            e.describe_lift(),
            e.mean_episode_length,
            e.mean_table_touches
        );
    }
    Ok(())
}

fn parse_device(name: &str) -> anyhow::Result<tch::Device> {
    Ok(ciql_server::learn::parse_device(name)?)
}

fn demos_generate(
    quality: &str,
    count: usize,
    seed: u64,
    out: &std::path::Path,
    json: bool,
) -> anyhow::Result<()> {
    use ciql_server::demos::{robosuite_hdf5, scripted};
    use ciql_server::sim::{registry::CompiledEnv, scene};
    let quality = scripted::Quality::parse(quality)?;
    let compiled = CompiledEnv::build("iiwa-lift-v1", seed, &scene::assets_dir())?;
    let started = std::time::Instant::now();
    let (demos, drawn) = scripted::generate_set(&compiled, quality, count, seed)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let name = format!("{}_{count}", serde_json::to_value(quality)?.as_str().unwrap_or("demos"));
    let env_args = serde_json::json!({ "env_name": "Lift", "ciql_env": compiled.spec.id, "robots": ["IIWA"], "controller": "OSC_POSE", "control_freq": compiled.spec.control_hz, "generator": "ciql scripted demonstrator", "quality": quality, "seed": seed });
    let (obs_path, sim_path) =
        (out.join(format!("{name}.obs.hdf5")), out.join(format!("{name}.sim.hdf5")));
    let file = |pick: fn(&scripted::ScriptedDemo) -> &robosuite_hdf5::RecordedDemo| {
        robosuite_hdf5::RecordedFile {
            env: "Lift".to_owned(),
            env_args: env_args.clone(),
            demos: demos.iter().map(|d| pick(d).clone()).collect(),
        }
    };
    robosuite_hdf5::write(&obs_path, &file(|d| &d.obs))?;
    robosuite_hdf5::write(&sim_path, &file(|d| &d.sim))?;
    let lengths: Vec<usize> = demos.iter().map(|d| d.obs.len()).collect();
    let successes = demos.iter().filter(|d| d.success).count();
    let noise: usize = demos
        .iter()
        .map(|d| d.obs.labels.as_ref().map_or(0, |l| l.iter().filter(|p| !**p).count()))
        .sum();
    let transitions: usize = lengths.iter().sum();
    let summary = serde_json::json!({
        "quality": quality,
        "count": demos.len(),
        "episodes_drawn": drawn,
        "success_rate": successes as f64 / demos.len().max(1) as f64,
        "length_min": lengths.iter().min(),
        "length_max": lengths.iter().max(),
        "length_mean": transitions as f64 / demos.len().max(1) as f64,
        "noise_fraction": noise as f64 / transitions.max(1) as f64,
        "obs_file": obs_path,
        "sim_file": sim_path,
        "seconds": started.elapsed().as_secs_f64(),
    });
    if json {
        println!("{summary}");
    } else {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}

fn bench_env(
    id: &str,
    scene_from: Option<&std::path::Path>,
    steps: usize,
    threads: Option<usize>,
    json: bool,
) -> anyhow::Result<()> {
    use ciql_server::sim::{bench, registry::CompiledEnv, scene};
    let assets = scene::assets_dir();
    let (compiled, scene_name) = match scene_from {
        None => {
            (CompiledEnv::build(id, 0, &assets)?, "composed from the installed assets".to_owned())
        }
        Some(path) => {
            let file = ciql_server::demos::robosuite_hdf5::read(path)?;
            let xml =
                file.demos.first().and_then(|d| d.model_file.as_deref()).with_context(|| {
                    format!("{} holds no demo with a model_file", path.display())
                })?;
            (CompiledEnv::recorded(id, xml, &assets)?, format!("recorded in {}", path.display()))
        }
    };
    let threads =
        threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let report = bench::run(&compiled, &scene_name, steps, threads)?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{}: {:.0} env steps/s on one thread, {:.0} on {} threads (scene {})",
            report.task,
            report.steps_per_sec_single,
            report.steps_per_sec_parallel,
            report.threads,
            report.scene
        );
    }
    Ok(())
}

fn env_parity(obs: &std::path::Path, sim: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let (report, demos) =
        ciql_server::sim::parity::check_files(obs, sim, &ciql_server::sim::scene::assets_dir())?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!(
        "{:<10} {:>12} {:>12} {:>9} {:>9} {:>9} {:>7}",
        "demo", "obs joint", "obs pose", "eef@5 mm", "eef@20", "eef@50", "lifted"
    );
    for d in &demos {
        let at = |h: usize| {
            d.replay_eef_err_mm
                .iter()
                .find(|(k, _)| *k == h)
                .map_or("-".to_owned(), |(_, e)| format!("{e:.2}"))
        };
        println!(
            "{:<10} {:>12.2e} {:>12.2e} {:>9} {:>9} {:>9} {:>7}",
            d.name,
            d.obs_max_err_joint,
            d.obs_max_err_pose,
            at(5),
            at(20),
            at(50),
            d.replay_lifted
        );
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

async fn serve(config: ServeConfig) -> anyhow::Result<()> {
    use ciql_server::jobs::{Scheduler, SchedulerConfig};
    let token = config.token()?;
    let tls = match (&config.tls_cert, &config.tls_key) {
        (Some(cert), Some(key)) => Some(api::Tls {
            cert: std::fs::read(cert)
                .with_context(|| format!("reading --tls-cert {}", cert.display()))?,
            key: std::fs::read(key)
                .with_context(|| format!("reading --tls-key {}", key.display()))?,
        }),
        _ => None,
    };
    // Before anything in the folder is touched: a second server on it exits here.
    let _lock = ciql_server::store::lock::FolderLock::acquire(&config.data_dir)?;
    let store = Store::open(&config.data_dir).await?;
    let start_id = store.record_start(ciql_server::VERSION, std::process::id()).await?;
    // Spools of uploads a killed server left behind were never stored: remove them, and
    // so are half-written saves of runs (the last whole save beside them stays).
    let _ = std::fs::remove_dir_all(config.data_dir.join("tmp"));
    ciql_server::learn::train::remove_partial_saves(&config.data_dir.join("jobs"));
    let listener =
        TcpListener::bind(config.addr).await.with_context(|| format!("binding {}", config.addr))?;
    let addr = listener.local_addr()?;
    if token.is_none() && !addr.ip().is_loopback() {
        tracing::warn!(%addr, "serving without a token on a non-loopback address: anyone who reaches it can call every RPC (set CIQL_TOKEN)");
    }
    let scheduler = Scheduler::start(
        store.clone(),
        SchedulerConfig {
            max_concurrent: config.concurrent_jobs(),
            max_queued: config.max_queued_jobs,
            data_dir: config.data_dir.clone(),
            assets: ciql_server::sim::scene::assets_dir(),
            max_crashes: config.max_job_crashes,
        },
        start_id,
    )
    .await?;
    let limits = api::Limits {
        max_message_bytes: config.max_message_bytes,
        max_upload_bytes: config.max_upload_bytes,
        max_inflight_upload_bytes: config.max_inflight_upload_bytes,
        max_job_memory_bytes: config.job_memory(),
        dataset: ciql_server::demos::dataset::Limits {
            max_trajectory_length: config.max_trajectory_length,
            max_transitions: config.max_dataset_transitions,
            ..Default::default()
        },
    };
    let ctx = Context::new(
        store.clone(),
        scheduler.clone(),
        config.data_dir.clone(),
        ciql_server::sim::scene::assets_dir(),
        limits,
    );
    tracing::info!(%addr, data_dir = %config.data_dir.display(), start_id, tls = tls.is_some(), token = token.is_some(), jobs = config.concurrent_jobs(), "ciqld serving");
    // The first line on stdout is the contract with scripts and tests that pass port 0.
    println!("ciqld: listening on {addr}");
    std::io::stdout().flush()?;

    let (stop, stopping) = tokio::sync::watch::channel(false);
    let signal = shutdown_signal()?;
    tokio::spawn(async move {
        signal.await;
        let _ = stop.send(true);
    });
    let mut on_stop = stopping.clone();
    let mut server =
        tokio::spawn(api::run(listener, ctx, api::Auth::new(token), tls, async move {
            let _ = on_stop.wait_for(|s| *s).await;
        }));
    let mut stopped = stopping.clone();
    tokio::select! {
        served = &mut server => served??,
        _ = stopped.wait_for(|s| *s) => match tokio::time::timeout(DRAIN, &mut server).await {
            Ok(served) => served??,
            // Long-lived streams (watch, control) would hold the server open forever.
            Err(_) => {
                tracing::warn!("calls still open {} s after the signal; closing them", DRAIN.as_secs());
                server.abort();
            }
        },
    }
    // Running jobs save their whole run and go back to the queue; they resume at the next start.
    scheduler.shutdown(std::time::Duration::from_secs(60)).await;
    store.close().await;
    tracing::info!("ciqld stopped");
    Ok(())
}

/// How long calls in flight may run on after SIGINT or SIGTERM.
const DRAIN: std::time::Duration = std::time::Duration::from_secs(10);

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
