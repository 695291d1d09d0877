//! `ciqld train`: one training from files, without a server (experiments, benchmarks).
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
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

pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    use crate::learn::{confidence::ConfidenceParams, objectives::Algorithm, train as learn_train};
    use crate::sim::{registry::CompiledEnv, scene};
    let algorithm = Algorithm::parse(&args.algorithm)?;
    let device = crate::learn::parse_device(&args.device)?;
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
    let (config, _) =
        crate::api::convert::train_config(algorithm, &settings, confidence, args.seed)?;
    let demos = super::read_demos(&args.demos)?;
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
    let threads = if args.threads > 0 { args.threads } else { super::cores() };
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
    let (last, _) = crate::learn::checkpoint::load(&args.out.join("last"), device)?;
    let alignment = crate::learn::reward::alignment(&last, &demos);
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
