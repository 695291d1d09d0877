//! `ciqld eval`: a saved checkpoint's success over held-out episodes, offline.
use std::path::PathBuf;
use std::time::Instant;

/// Evaluates a saved checkpoint offline (a training's DIR/best or DIR/last): grasp and
/// lift success over episodes with deterministic actions, mean length, table touches.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The checkpoint folder (manifest.json and the safetensors weights).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Episodes.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Seed of the first episode; training screens on 2^40.. and re-tests on 2^41.., so the
    /// default is a held-out set.
    #[arg(long, default_value_t = 2_000_000)]
    pub seed: u64,
    /// Episode length.
    #[arg(long, default_value_t = 500)]
    pub horizon: usize,
    /// cpu, or cuda on a GPU host.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Threads stepping the episodes' environments (16 episodes at a time, one batched
    /// actor forward per step on one libtorch thread); 0: one per core.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

impl EvalArgs {
    pub fn run(&self) -> anyhow::Result<()> {
        use crate::learn::{checkpoint as ckpt, evaluate};
        use crate::sim::{registry::CompiledEnv, scene};
        // The episodes' environments step over `threads` threads; the batched actor forward
        // is small enough for one libtorch thread.
        tch::set_num_threads(1);
        let threads = if self.threads > 0 { self.threads } else { super::cores() };
        let EvalArgs { checkpoint, episodes, seed, horizon, json, .. } = self;
        let (episodes, seed, horizon) = (*episodes, *seed, *horizon);
        let (learner, manifest) =
            ckpt::load(checkpoint, crate::learn::parse_device(&self.device)?)?;
        let compiled = CompiledEnv::build(&manifest.env.id, 0, &scene::assets_dir())?;
        let started = Instant::now();
        let e = evaluate::evaluate(&learner.policy(), &compiled, episodes, horizon, seed, threads)?;
        let seconds = started.elapsed().as_secs_f64();
        if *json {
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
}
