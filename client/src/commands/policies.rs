//! policies, act, reward, eval.
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use ciql_proto::v1::{self as pb, policies_client::PoliciesClient};
use serde_json::json;

use crate::Conn;
use crate::output::{self, evaluation_json, percent, policy_json, table};

#[derive(Debug, Args)]
pub struct ActArgs {
    /// Policy id.
    pub policy: i64,
    /// One observation: comma-separated numbers.
    #[arg(long, conflicts_with = "obs_file", required_unless_present = "obs_file")]
    pub obs: Option<String>,
    /// Observations, one per line (numbers separated by commas or spaces), or a JSON array.
    #[arg(long)]
    pub obs_file: Option<PathBuf>,
    /// best (default) or last.
    #[arg(long, default_value = "")]
    pub checkpoint: String,
    /// Sample from the policy instead of taking its mean.
    #[arg(long)]
    pub sample: bool,
}

#[derive(Debug, Args)]
pub struct RewardArgs {
    /// Policy id.
    pub policy: i64,
    /// Dataset id whose trajectories get their rewards recovered.
    #[arg(long)]
    pub dataset: i64,
    #[arg(long, default_value = "")]
    pub checkpoint: String,
    /// Write return against trajectory length (the paper's alignment figure) to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Policy id.
    pub policy: i64,
    #[arg(long, default_value_t = 10)]
    pub episodes: u32,
    /// First episode seed; default 2^40 (the screening episodes of training; 2000000.. are held out).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Actions per episode; default the env's horizon.
    #[arg(long, default_value_t = 0)]
    pub horizon: u32,
    #[arg(long, default_value = "")]
    pub checkpoint: String,
    /// Also record a video of each episode (at most 20) into this folder: the server
    /// renders them (H.264 MP4, each frame captioned with the step, the shaped reward, grasp
    /// and lift) and streams them here.
    #[arg(long, value_name = "OUT_DIR")]
    pub video: Option<PathBuf>,
    /// The videos' cameras, side by side (repeat for a second view): frontview (default),
    /// sideview, birdview, agentview.
    #[arg(long = "camera", value_name = "NAME")]
    pub cameras: Vec<String>,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Policy id.
    pub policy: i64,
    /// best (default) or last.
    #[arg(long, default_value = "")]
    pub checkpoint: String,
    /// onnx (the graphs and the weights) or safetensors (the weights alone).
    #[arg(long, default_value = "onnx")]
    pub format: String,
    /// The critic too, for the recovered reward r = Q(s, a) - gamma V(s').
    #[arg(long)]
    pub reward: bool,
    /// The new folder to write (refused where it exists). Files arrive into OUT.partial,
    /// each checked against its sha256; the folder is renamed into place when whole.
    #[arg(long)]
    pub out: PathBuf,
}

fn client(conn: &Conn) -> PoliciesClient<tonic::transport::Channel> {
    PoliciesClient::new(conn.channel.clone())
}

pub async fn list(conn: &Conn, job: Option<i64>) -> anyhow::Result<ExitCode> {
    let policies = client(conn)
        .list(
            conn.request(pb::ListPoliciesRequest { job_id: job.unwrap_or(0), env: String::new() })?,
        )
        .await?
        .into_inner()
        .policies;
    if conn.json {
        println!("{}", serde_json::Value::Array(policies.iter().map(policy_json).collect()));
        return Ok(ExitCode::SUCCESS);
    }
    let rows = policies
        .iter()
        .map(|p| {
            let ckpt = |kind: &str| {
                p.checkpoints.iter().find(|c| c.kind == kind).map_or("-".to_owned(), |c| {
                    match (&c.tested, c.grasp_success_rate) {
                        (Some(t), _) => {
                            format!("update {}: re-tested {}", c.step, output::grasp(t))
                        }
                        (None, Some(s)) => format!("update {} (screened {})", c.step, percent(s)),
                        (None, None) => format!("update {}", c.step),
                    }
                })
            };
            vec![
                p.id.to_string(),
                p.name.clone(),
                p.algorithm.clone(),
                p.env.clone(),
                if p.job_id > 0 { p.job_id.to_string() } else { "-".to_owned() },
                ckpt("best"),
                ckpt("last"),
                p.last_evaluation.as_ref().map_or("-".to_owned(), |e| {
                    format!("{} grasp, {} lift", output::grasp(e), output::lift(e))
                }),
            ]
        })
        .collect();
    println!(
        "{}",
        table(&["id", "name", "algorithm", "env", "job", "best", "last", "last evaluation"], rows)
    );
    Ok(ExitCode::SUCCESS)
}

/// Observations from `--obs 0.1,0.2,...` or a file: one per line (commas or spaces) or a
/// JSON array of numbers or of arrays.
fn parse_observations(obs: Option<&str>, file: Option<&Path>) -> anyhow::Result<Vec<f32>> {
    let text = match (obs, file) {
        (Some(s), _) => s.to_owned(),
        (None, Some(path)) => {
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?
        }
        (None, None) => anyhow::bail!("give --obs or --obs-file"),
    };
    if text.trim_start().starts_with('[') {
        let value: serde_json::Value =
            serde_json::from_str(&text).context("the observations are not valid JSON")?;
        let mut out = Vec::new();
        let mut push = |v: &serde_json::Value| -> anyhow::Result<()> {
            out.push(v.as_f64().with_context(|| format!("{v} is not a number"))? as f32);
            Ok(())
        };
        for v in value.as_array().into_iter().flatten() {
            match v.as_array() {
                Some(row) => row.iter().try_for_each(&mut push)?,
                None => push(v)?,
            }
        }
        return Ok(out);
    }
    text.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<f32>().with_context(|| format!("{s:?} is not a number")))
        .collect()
}

pub async fn act(
    conn: &Conn,
    policy: i64,
    obs: Option<&str>,
    file: Option<&Path>,
    checkpoint: String,
    sample: bool,
) -> anyhow::Result<ExitCode> {
    let observations = parse_observations(obs, file)?;
    let r = client(conn)
        .act(conn.request(pb::ActRequest {
            policy_id: policy,
            checkpoint,
            observations,
            sample,
        })?)
        .await?
        .into_inner();
    let width = r.actions.len() / (r.batch.max(1) as usize);
    let rows: Vec<&[f32]> = r.actions.chunks(width.max(1)).collect();
    if conn.json {
        println!("{}", json!({ "policy_id": policy, "batch": r.batch, "actions": rows }));
    } else {
        for row in rows {
            println!("{}", row.iter().map(|a| format!("{a:.5}")).collect::<Vec<_>>().join(" "));
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn reward(
    conn: &Conn,
    policy: i64,
    dataset: i64,
    checkpoint: String,
    plot: Option<&Path>,
) -> anyhow::Result<ExitCode> {
    let request = pb::RecoverRewardRequest {
        policy_id: policy,
        checkpoint,
        input: Some(pb::recover_reward_request::Input::DatasetId(dataset)),
    };
    let r = client(conn).recover_reward(conn.request(request)?).await?.into_inner();
    if let Some(path) = plot {
        crate::plot::return_against_length(
            path,
            &r.trajectories,
            r.pearson_return_length,
            &format!("policy {policy} on dataset {dataset}"),
        )?;
    }
    if conn.json {
        let t: Vec<_> = r.trajectories.iter().map(|t| json!({ "index": t.index, "name": t.name, "length": t.length, "return": t.discounted_return })).collect();
        println!(
            "{}",
            json!({ "policy_id": policy, "dataset_id": dataset, "pearson_return_length": r.pearson_return_length, "trajectories": t, "plot": plot })
        );
        return Ok(ExitCode::SUCCESS);
    }
    let rows = r
        .trajectories
        .iter()
        .map(|t| {
            vec![
                t.index.to_string(),
                t.name.clone(),
                t.length.to_string(),
                format!("{:.3}", t.discounted_return),
            ]
        })
        .collect();
    println!("{}", table(&["#", "trajectory", "length", "return"], rows));
    match r.pearson_return_length {
        Some(p) => println!(
            "Pearson r of return with length: {p:.3} (negative: shorter demonstrations earn more)"
        ),
        None => println!("Pearson r of return with length: undefined (fewer than two lengths)"),
    }
    if let Some(path) = plot {
        println!("wrote {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn export(conn: &Conn, a: ExportArgs) -> anyhow::Result<ExitCode> {
    use sha2::Digest as _;
    use tokio_stream::StreamExt as _;
    if a.out.exists() {
        anyhow::bail!("--out {}: exists; export writes a new folder", a.out.display());
    }
    let partial = a.out.with_extension("partial");
    let _ = std::fs::remove_dir_all(&partial);
    let request = pb::ExportPolicyRequest {
        policy_id: a.policy,
        checkpoint: a.checkpoint,
        format: a.format,
        reward: a.reward,
    };
    let written = async {
        let mut stream = client(conn).export(conn.request(request)?).await?.into_inner();
        std::fs::create_dir_all(&partial)
            .with_context(|| format!("creating {}", partial.display()))?;
        let (mut files, mut current) = (Vec::new(), None::<(String, Vec<u8>)>);
        while let Some(chunk) = stream.next().await {
            let chunk = chunk?;
            if chunk.name.is_empty()
                || chunk.name.contains(['/', '\\'])
                || chunk.name.starts_with('.')
            {
                anyhow::bail!("the server sent a file named {:?}", chunk.name);
            }
            let (name, mut data) = match current.take() {
                Some((name, data)) if name == chunk.name => (name, data),
                Some((name, _)) => anyhow::bail!("{name} ended without its last chunk"),
                None => (chunk.name.clone(), Vec::new()),
            };
            data.extend_from_slice(&chunk.data);
            if !chunk.last {
                current = Some((name, data));
                continue;
            }
            let sha = hex::encode(sha2::Sha256::digest(&data));
            if sha != chunk.sha256 || data.len() as u64 != chunk.bytes {
                anyhow::bail!("{name} arrived altered ({} bytes, sha256 {sha})", data.len());
            }
            std::fs::write(partial.join(&name), &data)
                .with_context(|| format!("writing {}", partial.join(&name).display()))?;
            files.push((name, data.len()));
        }
        if let Some((name, _)) = current {
            anyhow::bail!("{name} ended without its last chunk");
        }
        std::fs::rename(&partial, &a.out)
            .with_context(|| format!("renaming {} to {}", partial.display(), a.out.display()))?;
        Ok(files)
    }
    .await;
    let files = match written {
        Ok(files) => files,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            return Err(e);
        }
    };
    if conn.json {
        let list: Vec<_> = files.iter().map(|(n, b)| json!({ "name": n, "bytes": b })).collect();
        println!("{}", json!({ "policy_id": a.policy, "out": a.out, "files": list }));
    } else {
        for (name, bytes) in &files {
            println!("{:>10}  {}", bytes, a.out.join(name).display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn eval(conn: &Conn, a: crate::EvalArgs) -> anyhow::Result<ExitCode> {
    let crate::EvalArgs { policy, episodes, seed, horizon, checkpoint, video, cameras } = a;
    let r = client(conn)
        .evaluate(conn.request(pb::EvaluateRequest {
            policy_id: policy,
            checkpoint: checkpoint.clone(),
            episodes,
            seed,
            horizon,
        })?)
        .await?
        .into_inner();
    let e = r.evaluation.unwrap_or_default();
    // The same episodes (seeds), recorded.
    let mut videos = Vec::new();
    if let Some(dir) = &video {
        let request = pb::RenderPolicyRequest {
            policy_id: policy,
            checkpoint,
            episodes,
            seed,
            horizon,
            video: super::video::options(&cameras),
        };
        let stream = client(conn).render(conn.request(request)?).await?.into_inner();
        videos = super::video::save(stream, dir, conn.json).await?;
    }
    if conn.json {
        println!(
            "{}",
            json!({ "policy_id": policy, "evaluation": evaluation_json(r.evaluation.as_ref()), "seconds": r.seconds, "videos": videos })
        );
    } else {
        println!(
            "policy {policy}: grasp success {}, lift success {} (95% Wilson intervals), mean length {:.1}, table touches {:.2} per episode ({:.1} s)",
            output::grasp(&e),
            output::lift(&e),
            e.mean_episode_length,
            e.mean_table_touches,
            r.seconds
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observations_parse_from_text_and_json() {
        assert_eq!(parse_observations(Some("1, 2 3"), None).unwrap(), [1.0, 2.0, 3.0]);
        assert_eq!(
            parse_observations(Some("[[1, 2], [3, 4]]"), None).unwrap(),
            [1.0, 2.0, 3.0, 4.0]
        );
        assert_eq!(parse_observations(Some("[5, 6]"), None).unwrap(), [5.0, 6.0]);
        assert!(parse_observations(Some("1, x"), None).is_err());
    }
}
