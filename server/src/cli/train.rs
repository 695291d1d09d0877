//! `ciqld train`: one training from files, without a server (experiments, benchmarks).
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;

use crate::learn::learner::{FilterForm, Init};
use crate::learn::objectives::Chi2Weighting;
use crate::learn::overrides::Overrides;
use crate::learn::precision::PrecisionSetting;
use crate::learn::train::WarmupPolicy;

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
    /// Updates (the budget); default the preset's (50 000; paper 500 000).
    #[arg(long)]
    updates: Option<usize>,
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// cpu, or cuda on a GPU host.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// default (batch 256, lr 3e-5 falling linearly to 3e-6 by update 60 000 and held there,
    /// alpha 1e-3), paper (all the authors' run settings: batch 1024, lr 5e-6, alpha 1e-3,
    /// 500 000 updates, re-test on 10 test seeds) or iq-learn
    /// (IQ-Learn's MuJoCo settings: batch 256, critic lr 3e-4, actor lr 3e-5, alpha 1e-2).
    /// Each flag below left out keeps the preset's value.
    #[arg(long, default_value = "default")]
    preset: String,
    /// Noise angle theta_n, degrees.
    #[arg(long, default_value_t = 60.0)]
    theta_n: f64,
    /// Batch size (expert and agent each).
    #[arg(long)]
    batch: Option<usize>,
    /// Critic learning rate.
    #[arg(long)]
    critic_lr: Option<f64>,
    /// Actor learning rate.
    #[arg(long)]
    actor_lr: Option<f64>,
    /// Entropy temperature alpha_ent.
    #[arg(long)]
    alpha_ent: Option<f64>,
    /// Two Q networks, V(s) and V(s') from their minimum (every preset: one, as the paper).
    #[arg(long)]
    twin_critic: bool,
    /// The levers against the late collapse (each off in every preset; docs/guide.md).
    /// The rate of a Polyak-averaged copy of the actor (0: none); with it, screening, the
    /// re-test and serving act with the average.
    #[arg(long)]
    actor_polyak: Option<f64>,
    /// The actor steps once every N critic updates (every preset: 1).
    #[arg(long)]
    actor_every: Option<usize>,
    /// beta of a confidence-weighted behaviour-cloning term on the actor (TD3+BC's form).
    #[arg(long)]
    bc_weight: Option<f64>,
    /// lambda of a gradient penalty on the critic between expert and agent samples.
    #[arg(long)]
    grad_penalty: Option<f64>,
    /// Weight of a chi-square term at the current policy's actions.
    #[arg(long)]
    policy_chi2: Option<f64>,
    /// Bound Q to +-1/(1-gamma): Q = B tanh(q / B).
    #[arg(long)]
    bounded_q: bool,
    /// Normalise observations by the expert set's mean and std (stored with checkpoints).
    #[arg(long)]
    obs_norm: bool,
    /// Both learning rates fall linearly to this fraction of the preset's by update
    /// --lr-decay-updates (default preset 0.1; paper and iq-learn 1, constant).
    #[arg(long)]
    lr_end_factor: Option<f64>,
    /// The update by which the rates reach --lr-end-factor and stay there, or the last where
    /// the run is shorter (0: the last update; default preset 60000, the others 0).
    #[arg(long)]
    lr_decay_updates: Option<usize>,
    /// Environment steps before the first update (every preset: 2000).
    #[arg(long)]
    warmup: Option<usize>,
    /// Who takes the warm-up steps: initial (the untrained policy, the authors' runs and
    /// every preset) or random (uniform actions).
    #[arg(long)]
    warmup_policy: Option<String>,
    /// Draw agent batches with replacement (every preset: without, the authors' runs).
    #[arg(long)]
    agent_batches_with_replacement: bool,
    /// Initial weights: orthogonal (zero biases, the authors' runs and every preset) or
    /// torch-default.
    #[arg(long)]
    init: Option<String>,
    /// CIQL-E's (and IQ-Learn(filter)'s) chi-square term: squared (the authors' code and
    /// every preset) or linear (Eq. 9 as printed).
    #[arg(long)]
    ciqle_chi2: Option<String>,
    /// IQ-Learn(filter)'s form: authors (lambda 1, weights 0 / 1 / actuator; every preset) or
    /// binary.
    #[arg(long)]
    filter: Option<String>,
    /// The update's matmuls: auto (bf16 where the CPU has AMX-BF16 or AVX512-BF16; every
    /// preset), fp32 or bf16.
    #[arg(long)]
    precision: Option<String>,
    /// Step the environment after each update instead of beside it.
    #[arg(long)]
    no_overlap: bool,
    /// Screen every N updates (0: never): a cheap evaluation (lift criterion) that ranks
    /// checkpoints. Every preset: 1000.
    #[arg(long)]
    screen_every: Option<usize>,
    /// Screening episodes (every preset: 10).
    #[arg(long)]
    screen_episodes: Option<usize>,
    /// Screening episode length (every preset: 200).
    #[arg(long)]
    screen_horizon: Option<usize>,
    /// Screened checkpoints kept, by score, for the re-test (every preset: 5).
    #[arg(long)]
    keep_top: Option<usize>,
    /// Stop the updates once N have passed without a better screening, then re-test
    /// (0: run the whole budget; every preset: 0).
    #[arg(long)]
    patience: Option<usize>,
    /// Re-test episodes per test seed at the end (0: no re-test; every preset: 100).
    #[arg(long)]
    test_episodes: Option<usize>,
    /// Test seeds of the re-test (default 2; paper 10).
    #[arg(long)]
    test_seeds: Option<usize>,
    /// Re-test episode length (every preset: 500).
    #[arg(long)]
    test_horizon: Option<usize>,
    /// Cores the run may use (libtorch's threads for the updates, one fewer with the
    /// environment beside them; evaluations step over all); 0: all.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Output folder: best/ and last/ checkpoints, resume/ (the whole run), metrics.jsonl,
    /// summary.json.
    #[arg(long)]
    out: PathBuf,
    /// Save the whole run every N updates (every preset: 10 000).
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Continue the run saved in OUT/resume exactly where it stopped (same settings).
    #[arg(long)]
    resume: bool,
}

impl TrainArgs {
    /// The flags over the preset: one mapping (and one set of checks) with a job's settings.
    fn overrides(&self) -> crate::error::Result<Overrides> {
        fn named<T>(
            s: &Option<String>,
            parse: fn(&str) -> crate::error::Result<T>,
        ) -> crate::error::Result<Option<T>> {
            s.as_deref().map(parse).transpose()
        }
        Ok(Overrides {
            preset: self.preset.clone(),
            updates: self.updates,
            batch: self.batch,
            critic_lr: self.critic_lr,
            actor_lr: self.actor_lr,
            alpha_ent: self.alpha_ent,
            twin_critic: self.twin_critic.then_some(true),
            init: named(&self.init, Init::parse)?,
            ciqle_chi2: named(&self.ciqle_chi2, Chi2Weighting::parse)?,
            filter: named(&self.filter, FilterForm::parse)?,
            warmup_steps: self.warmup,
            warmup_policy: named(&self.warmup_policy, WarmupPolicy::parse)?,
            distinct_agent_batches: self.agent_batches_with_replacement.then_some(false),
            screen_every: self.screen_every,
            screen_episodes: self.screen_episodes,
            screen_horizon: self.screen_horizon,
            keep_top: self.keep_top,
            patience: self.patience,
            test_episodes: self.test_episodes,
            test_seeds: self.test_seeds,
            test_horizon: self.test_horizon,
            checkpoint_every: self.checkpoint_every,
            lr_end_factor: self.lr_end_factor,
            lr_decay_updates: self.lr_decay_updates,
            precision: named(&self.precision, PrecisionSetting::parse)?,
            overlap: self.no_overlap.then_some(false),
            actor_polyak: self.actor_polyak,
            actor_every: self.actor_every,
            bc_weight: self.bc_weight,
            grad_penalty: self.grad_penalty,
            policy_chi2: self.policy_chi2,
            bounded_q: self.bounded_q.then_some(true),
            obs_norm: self.obs_norm.then_some(true),
            ..Overrides::default()
        })
    }
}

pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    use crate::learn::{confidence::ConfidenceParams, objectives::Algorithm, train as learn_train};
    use crate::sim::{registry::CompiledEnv, scene};
    let algorithm = Algorithm::parse(&args.algorithm)?;
    let device = crate::learn::parse_device(&args.device)?;
    let confidence = ConfidenceParams { theta_n_deg: args.theta_n, ..ConfidenceParams::default() };
    let config = args.overrides()?.apply(algorithm, confidence, args.seed)?;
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
        learn_train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: learn_train::Compute { device, threads },
            out: &args.out,
            resume: args.resume,
        },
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
                learn_train::Progress::StoppedEarly { step, best_step } => eprintln!(
                    "{} stopped at update {step} of {}: no better screening in the {} updates \
                     since {best_step}",
                    algorithm.name(),
                    config.updates,
                    step - best_step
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

#[cfg(test)]
mod tests {
    use clap::Parser as _;

    use super::*;
    use crate::learn::{confidence::ConfidenceParams, objectives::Algorithm};

    fn config(flags: &[&str]) -> crate::learn::train::TrainConfig {
        #[derive(clap::Parser)]
        struct Flags {
            #[command(flatten)]
            train: TrainArgs,
        }
        let base = ["train", "--algorithm", "ciql-a", "--demos", "d.hdf5", "--out", "o"];
        let args = Flags::try_parse_from(base.iter().chain(flags)).unwrap().train;
        args.overrides().unwrap().apply(Algorithm::CiqlA, ConfidenceParams::default(), 0).unwrap()
    }

    #[test]
    fn flags_left_out_keep_the_presets_values() {
        // They once had defaults of their own that replaced the paper preset's budget and
        // test seeds.
        let paper = config(&["--preset", "paper"]);
        assert_eq!(
            paper,
            crate::learn::train::TrainConfig::preset("paper", Algorithm::CiqlA).unwrap()
        );
        let set = config(&[
            "--preset",
            "paper",
            "--updates",
            "900",
            "--test-seeds",
            "3",
            "--no-overlap",
            "--warmup-policy",
            "random",
            "--patience",
            "300",
        ]);
        assert_eq!(
            (set.updates, set.test_seeds, set.overlap, set.learner.batch, set.patience),
            (900, 3, false, 1024, 300)
        );
        assert_eq!(set.warmup_policy, WarmupPolicy::Random);
    }
}
