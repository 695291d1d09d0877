//! `ciqld demos`: the scripted demonstrator, and looking into robosuite HDF5 files.
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use clap::Subcommand;

use crate::demos::Trajectory;

#[derive(Debug, Subcommand)]
pub enum DemosCommand {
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
pub struct ScoreArgs {
    /// robosuite HDF5 files of 50-number observations (repeat the flag).
    #[arg(long = "demos", required = true)]
    pub demos: Vec<PathBuf>,
    /// The environment whose spec names the end-effector and target slices.
    #[arg(long, default_value = "iiwa-lift-v1")]
    pub env: String,
    /// Noise angle theta_n, degrees, in (0, 180].
    #[arg(long, default_value_t = 60.0)]
    pub theta_n: f64,
    /// Sigmoid sharpness mu.
    #[arg(long, default_value_t = 10.0)]
    pub mu: f64,
    /// Actuator-stage rule: paper (reward >= 0.45 -> 1.5, 0.40..0.45 -> 1.0) or none.
    #[arg(long, default_value = "paper")]
    pub actuator: String,
}

impl DemosCommand {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            DemosCommand::Score(args) => score(&args),
            DemosCommand::Inspect { demos, demo, step } => inspect(&demos, demo, step),
            DemosCommand::Generate { quality, count, seed, out, json } => {
                generate(&quality, count, seed, &out, json)
            }
        }
    }
}

fn inspect(path: &Path, demo: usize, step: usize) -> anyhow::Result<()> {
    let file = crate::demos::robosuite_hdf5::read(path)?;
    let n = file.demos.len();
    let d = file
        .demos
        .get(demo)
        .with_context(|| format!("--demo {demo}: {} holds {n} demonstrations", path.display()))?;
    anyhow::ensure!(step < d.len(), "--step {step}: {} has {} transitions", d.name, d.len());
    let row = |v: &[f64]| v[step * d.state_dim()..(step + 1) * d.state_dim()].to_vec();
    let json = serde_json::json!({
        "name": d.name,
        "length": d.len(),
        "step": step,
        "observation": row(d.states()),
        "action": d.actions()[step],
        "reward": d.rewards.get(step),
        "next_observation": row(d.next_states()),
        "label": d.labels.as_ref().map(|l| l[step]),
    });
    println!("{json}");
    Ok(())
}

fn score(args: &ScoreArgs) -> anyhow::Result<()> {
    use crate::learn::confidence::{self, ActuatorRule, ConfidenceParams};
    let actuator = match args.actuator.as_str() {
        "paper" => ActuatorRule::PAPER_LIFT,
        "none" => ActuatorRule::None,
        other => anyhow::bail!("--actuator {other:?}: expected paper or none"),
    };
    let params = ConfidenceParams { theta_n_deg: args.theta_n, mu: args.mu, actuator };
    let spec = crate::sim::registry::spec(&args.env)?;
    let demos = super::read_demos(&args.demos)?;
    let weights = confidence::score_demos(&demos, &spec, &params)?;
    let flat: Vec<f64> = weights.iter().flatten().copied().collect();
    let labels: Option<Vec<bool>> =
        demos.iter().map(|d| d.labels.clone()).collect::<Option<Vec<_>>>().map(|l| l.concat());
    let summary = confidence::summarise(&flat, labels.as_deref());
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

fn generate(quality: &str, count: usize, seed: u64, out: &Path, json: bool) -> anyhow::Result<()> {
    use crate::demos::{robosuite_hdf5, scripted};
    use crate::sim::{registry::CompiledEnv, scene};
    let quality = scripted::Quality::parse(quality)?;
    let compiled = CompiledEnv::build("iiwa-lift-v1", seed, &scene::assets_dir())?;
    let started = std::time::Instant::now();
    let (demos, drawn) = scripted::generate_set(&compiled, quality, count, seed)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let name = format!("{}_{count}", serde_json::to_value(quality)?.as_str().unwrap_or("demos"));
    let env_args = serde_json::json!({ "env_name": "Lift", "ciql_env": compiled.spec.id, "robots": ["IIWA"], "controller": "OSC_POSE", "control_freq": compiled.spec.control_hz, "generator": "ciql scripted demonstrator", "quality": quality, "seed": seed });
    let (obs_path, sim_path) =
        (out.join(format!("{name}.obs.hdf5")), out.join(format!("{name}.sim.hdf5")));
    let file = |pick: fn(&scripted::ScriptedDemo) -> &Trajectory| robosuite_hdf5::RecordedFile {
        env: "Lift".to_owned(),
        env_args: env_args.clone(),
        demos: demos.iter().map(|d| pick(d).clone()).collect(),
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
