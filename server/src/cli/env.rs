//! `ciqld env`: what each environment is (the README's tables), and checks of the
//! simulation against recorded robosuite data.
use std::path::{Path, PathBuf};

use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Describes environments: each observation slice's meaning, frame, unit and robosuite
    /// key, each action number's scale, the controller and the robosuite conventions (what
    /// `ciql.v1.Envs` answers). `--markdown` prints the README's section.
    Describe {
        /// Only this environment (default: every one).
        id: Option<String>,
        /// Markdown tables (the README's "Environments" section) instead of JSON.
        #[arg(long)]
        markdown: bool,
    },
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

impl EnvCommand {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            EnvCommand::Describe { id, markdown } => describe(id.as_deref(), markdown),
            EnvCommand::Parity { obs, sim, json } => parity(&obs, &sim, json),
        }
    }
}

fn describe(id: Option<&str>, markdown: bool) -> anyhow::Result<()> {
    use crate::sim::registry;
    let specs = match id {
        Some(id) => vec![registry::spec(id)?],
        None => registry::ENV_IDS.iter().map(|id| registry::spec(id)).collect::<Result<_, _>>()?,
    };
    if markdown {
        print!("{}", registry::markdown_all(&specs));
    } else {
        println!("{}", serde_json::to_string_pretty(&specs)?);
    }
    Ok(())
}

fn parity(obs: &Path, sim: &Path, json: bool) -> anyhow::Result<()> {
    let (report, demos) =
        crate::demos::parity::check_files(obs, sim, &crate::sim::scene::assets_dir())?;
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
