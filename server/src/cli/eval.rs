//! `ciqld eval`: a saved checkpoint's success over held-out episodes, offline.
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::error::Error;
use crate::learn::learner::Policy;
use crate::sim::registry::CompiledEnv;
use crate::video::record::{self, Rollouts};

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
    /// Also write a video of each episode into this folder (`episode-000.mp4`, ...: H.264
    /// MP4 at the control rate, each frame captioned with the step, the shaped reward and
    /// its terms, grasp and lift). Needs an EGL device (a GPU's, or Mesa's software one).
    #[arg(long, value_name = "OUT_DIR")]
    pub video: Option<PathBuf>,
    /// The videos' cameras, side by side (repeat for a second view): frontview (default),
    /// sideview, birdview, agentview.
    #[arg(long = "camera", value_name = "NAME")]
    pub cameras: Vec<String>,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

impl EvalArgs {
    pub fn run(&self) -> anyhow::Result<()> {
        use crate::learn::{checkpoint as ckpt, evaluate};
        use crate::sim::scene;
        // The episodes' environments step over `threads` threads; the batched actor forward
        // is small enough for one libtorch thread.
        tch::set_num_threads(1);
        let threads = if self.threads > 0 { self.threads } else { super::cores() };
        let EvalArgs { checkpoint, episodes, seed, horizon, json, .. } = self;
        // Checked before anything runs.
        let cameras = crate::video::render::cameras("--camera", self.cameras.clone())?;
        let (episodes, seed, horizon) = (*episodes, *seed, *horizon);
        let (learner, manifest) =
            ckpt::load(checkpoint, crate::learn::parse_device(&self.device)?)?;
        let compiled = CompiledEnv::build(&manifest.env.id, 0, &scene::assets_dir())?;
        let started = Instant::now();
        let e = evaluate::evaluate(&learner.policy(), &compiled, episodes, horizon, seed, threads)?;
        let seconds = started.elapsed().as_secs_f64();
        let videos = match &self.video {
            Some(dir) => {
                let plan = Rollouts { episodes, horizon, seed_base: seed, cameras };
                write_videos(dir, &learner.policy(), &compiled, &plan, *json)?
            }
            None => Vec::new(),
        };
        if *json {
            let (grasp, lift) = (e.grasp_ci95(), e.lift_ci95());
            println!(
                "{}",
                serde_json::json!({
                    "checkpoint": checkpoint, "updates": manifest.updates, "seed": seed, "episodes": e.episodes,
                    "grasp_success_rate": e.grasp_success_rate, "grasp_ci95": [grasp.0, grasp.1],
                    "lift_success_rate": e.lift_success_rate, "lift_ci95": [lift.0, lift.1],
                    "evaluation": e, "seconds": seconds, "videos": videos,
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

/// Records `plan`'s episodes into `dir` (each file written whole, then renamed into place),
/// saying so on stderr (stdout under `--json` is the one JSON object); returns what each
/// video holds, for the JSON.
fn write_videos(
    dir: &Path,
    policy: &Policy,
    compiled: &CompiledEnv,
    plan: &Rollouts,
    quiet_stdout: bool,
) -> anyhow::Result<Vec<serde_json::Value>> {
    let mut written = Vec::new();
    record::rollouts(policy, compiled, plan, &|| false, &mut |video| {
        // Made once the first video exists: a machine that cannot render gets no folder.
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
        let path = dir.join(&video.name);
        super::write_atomically(&path, &video.mp4)?;
        let line = format!(
            "wrote {} ({} frames of {}x{} at {} fps, seed {}, grasp {}, lift {})",
            path.display(),
            video.frames,
            video.width,
            video.height,
            video.fps,
            video.seed,
            if video.grasped { "yes" } else { "no" },
            if video.lifted { "yes" } else { "no" },
        );
        if quiet_stdout {
            eprintln!("{line}")
        } else {
            println!("{line}")
        }
        written.push(serde_json::json!({
            "path": path, "frames": video.frames, "width": video.width, "height": video.height,
            "fps": video.fps, "seed": video.seed, "grasped": video.grasped, "lifted": video.lifted,
        }));
        Ok(())
    })?;
    Ok(written)
}
