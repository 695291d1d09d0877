//! `ciqld export`: a checkpoint folder as files that run without ciqld (ONNX graphs,
//! safetensors weights, policy.json), offline.
use std::path::PathBuf;

use crate::export::{self, Options, Provenance};

/// Exports a saved checkpoint (a training's DIR/best or DIR/last) into a new folder: the
/// actor as ONNX (actor.onnx: observation in, the deterministic action out, as Act; and
/// actor_sampled.onnx with a noise input), with --reward the critic (critic.onnx: Q(s, a)),
/// the same weights as safetensors, and policy.json (spaces, settings, every file's sha256).
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The checkpoint folder (manifest.json and the safetensors weights).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// onnx (the graphs and the weights) or safetensors (the weights alone).
    #[arg(long, default_value = "onnx")]
    pub format: String,
    /// The critic too, for the recovered reward r = Q(s, a) - gamma V(s').
    #[arg(long)]
    pub reward: bool,
    /// The new folder to write (refused where it exists).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let options =
        Options { format: args.format, reward: args.reward, provenance: Provenance::default() };
    export::export(&args.checkpoint, &args.out, &options)?;
    println!("exported {} into {}", args.checkpoint.display(), args.out.display());
    Ok(())
}
