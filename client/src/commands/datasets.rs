//! upload, datasets list|show|delete|combine, score, demos generate.
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use ciql_proto::v1::{self as pb, datasets_client::DatasetsClient};
use serde_json::json;
use tokio::io::AsyncReadExt as _;

use crate::Conn;
use crate::output::{dataset_json, format_name, histogram_json, table};

#[derive(Debug, Args)]
pub struct UploadArgs {
    /// HDF5 files of demonstrations.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Dataset name (one file only); default: the file name without .hdf5 and .obs.
    #[arg(long)]
    pub name: Option<String>,
    /// The environment they were recorded in.
    #[arg(long, default_value = "iiwa-lift-v1")]
    pub env: String,
    #[arg(long, default_value = "")]
    pub description: String,
}

#[derive(Debug, Subcommand)]
pub enum DatasetsCommand {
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
pub struct ScoreArgs {
    /// Dataset id.
    pub dataset: i64,
    /// Noise angle theta_n, degrees, in (0, 180]; default 60.
    #[arg(long)]
    pub theta_n: Option<f64>,
    #[command(flatten)]
    pub confidence: ConfidenceArgs,
    /// Write confidence_histogram.png and confidence_trajectories.png into this folder.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Print (or with --json, include) the weights of every transition.
    #[arg(long)]
    pub weights: bool,
}

#[derive(Debug, Subcommand)]
pub enum DemosCommand {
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

/// HDF5's signature, the first 8 bytes of every HDF5 file.
const HDF5_MAGIC: &[u8; 8] = b"\x89HDF\r\n\x1a\n";
const CHUNK: usize = 1 << 20;

fn client(conn: &Conn) -> DatasetsClient<tonic::transport::Channel> {
    DatasetsClient::new(conn.channel.clone()).max_decoding_message_size(64 << 20)
}

/// The default dataset name of a file: `better_30.obs.hdf5` -> `better_30`.
fn name_of(path: &Path) -> String {
    let file = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = file.trim_end_matches(".hdf5").trim_end_matches(".h5").trim_end_matches(".obs");
    stem.chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') { c } else { '_' })
        .collect()
}

async fn upload_one(
    conn: &Conn,
    path: &Path,
    name: String,
    env: &str,
    description: &str,
) -> anyhow::Result<pb::UploadResponse> {
    let mut file =
        tokio::fs::File::open(path).await.with_context(|| format!("opening {}", path.display()))?;
    let size = file.metadata().await?.len();
    let mut magic = [0u8; 8];
    if file.read_exact(&mut magic).await.is_err() || &magic != HDF5_MAGIC {
        anyhow::bail!(
            "{} is not an HDF5 file (ciql uploads robosuite or robomimic HDF5 files)",
            path.display()
        );
    }
    let progress = if conn.json {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(size)
    };
    progress.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec}",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    progress.set_message(name.clone());
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let header = pb::UploadHeader {
        name,
        env: env.to_owned(),
        format: pb::DatasetFormat::Hdf5.into(),
        description: description.to_owned(),
    };
    tx.send(pb::UploadRequest { item: Some(pb::upload_request::Item::Header(header)) }).await?;
    let bar = progress.clone();
    let reader = tokio::spawn(async move {
        let mut first = magic.to_vec();
        loop {
            let mut chunk = std::mem::take(&mut first);
            let start = chunk.len();
            chunk.resize(CHUNK, 0);
            let n = file.read(&mut chunk[start..]).await?;
            chunk.truncate(start + n);
            if chunk.is_empty() {
                return Ok::<_, std::io::Error>(());
            }
            bar.inc(chunk.len() as u64);
            if tx
                .send(pb::UploadRequest { item: Some(pb::upload_request::Item::Chunk(chunk)) })
                .await
                .is_err()
            {
                return Ok(());
            }
        }
    });
    let response =
        client(conn).upload(conn.request(tokio_stream::wrappers::ReceiverStream::new(rx))?).await;
    reader.await??;
    progress.finish_and_clear();
    Ok(response?.into_inner())
}

pub async fn upload(
    conn: &Conn,
    files: &[PathBuf],
    name: Option<String>,
    env: &str,
    description: &str,
) -> anyhow::Result<ExitCode> {
    if name.is_some() && files.len() > 1 {
        anyhow::bail!(
            "--name names one dataset; give one file, or leave --name out to name each after its file"
        );
    }
    let mut out = Vec::new();
    for path in files {
        let n = name.clone().unwrap_or_else(|| name_of(path));
        let r = upload_one(conn, path, n, env, description)
            .await
            .with_context(|| format!("uploading {}", path.display()))?;
        let d = r.dataset.unwrap_or_default();
        if conn.json {
            out.push(json!({ "file": path, "existing": r.existing, "dataset": dataset_json(&d) }));
        } else {
            let what = if r.existing { "already stored as" } else { "stored as" };
            println!(
                "{}: {what} dataset {} {:?} ({} trajectories, {} transitions, {})",
                path.display(),
                d.id,
                d.name,
                d.trajectories,
                d.transitions,
                d.env
            );
        }
    }
    if conn.json {
        println!("{}", serde_json::Value::Array(out));
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn list(conn: &Conn, env: Option<String>) -> anyhow::Result<ExitCode> {
    let datasets = client(conn)
        .list(conn.request(pb::ListDatasetsRequest { env: env.unwrap_or_default() })?)
        .await?
        .into_inner()
        .datasets;
    if conn.json {
        println!("{}", serde_json::Value::Array(datasets.iter().map(dataset_json).collect()));
        return Ok(ExitCode::SUCCESS);
    }
    let rows = datasets
        .iter()
        .map(|d| {
            vec![
                d.id.to_string(),
                d.name.clone(),
                d.env.clone(),
                format_name(d.format).to_owned(),
                d.trajectories.to_string(),
                d.transitions.to_string(),
                format!("{}-{}", d.min_length, d.max_length),
                if d.labelled { "yes" } else { "no" }.to_owned(),
                d.created_at.clone(),
            ]
        })
        .collect();
    println!(
        "{}",
        table(
            &[
                "id",
                "name",
                "env",
                "format",
                "trajectories",
                "transitions",
                "lengths",
                "labels",
                "created"
            ],
            rows
        )
    );
    Ok(ExitCode::SUCCESS)
}

/// `datasets show --video`: which trajectories to replay into which folder.
#[derive(Debug)]
pub struct Replay {
    pub dir: PathBuf,
    pub trajectories: Vec<u32>,
    pub cameras: Vec<String>,
}

pub async fn show(conn: &Conn, dataset: &str, replay: Option<Replay>) -> anyhow::Result<ExitCode> {
    let request = match dataset.parse::<i64>() {
        Ok(id) => pb::GetDatasetRequest { id, name: String::new() },
        Err(_) => pb::GetDatasetRequest { id: 0, name: dataset.to_owned() },
    };
    let d = client(conn).get(conn.request(request)?).await?.into_inner();
    let mut videos = Vec::new();
    if let Some(replay) = &replay {
        let request = pb::RenderDatasetRequest {
            dataset_id: d.id,
            trajectories: replay.trajectories.clone(),
            params: None,
            video: super::video::options(&replay.cameras),
        };
        let stream = client(conn).render(conn.request(request)?).await?.into_inner();
        videos = super::video::save(stream, &replay.dir, conn.json).await?;
    }
    if conn.json {
        let mut out = dataset_json(&d);
        if replay.is_some() {
            out["videos"] = serde_json::Value::Array(videos);
        }
        println!("{out}");
        return Ok(ExitCode::SUCCESS);
    }
    println!("dataset      {} {:?}", d.id, d.name);
    println!(
        "env          {} ({} observations, {} actions)",
        d.env, d.observation_size, d.action_size
    );
    println!("format       {}", format_name(d.format));
    if !d.description.is_empty() {
        println!("description  {}", d.description);
    }
    println!(
        "trajectories {} ({} transitions; lengths {} to {}, mean {:.1})",
        d.trajectories, d.transitions, d.min_length, d.max_length, d.mean_length
    );
    println!("labels       {}", if d.labelled { "every transition" } else { "none" });
    for p in &d.parts {
        println!("part         {} trajectories of dataset {}", p.trajectories, p.dataset_id);
    }
    println!("sha256       {}", d.sha256);
    println!("created      {}", d.created_at);
    if let Some(h) = &d.length_histogram {
        println!("lengths");
        print_histogram(h, |lo, hi| format!("{lo:>6.0} - {hi:<6.0} "), 4);
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn delete(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    let r = client(conn).delete(conn.request(pb::DeleteDatasetRequest { id })?).await?.into_inner();
    if conn.json {
        println!("{}", json!({ "deleted": id, "trajectories_removed": r.trajectories_removed }));
    } else {
        println!(
            "deleted dataset {id} ({} trajectories no other dataset held were removed)",
            r.trajectories_removed
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn combine(
    conn: &Conn,
    name: String,
    datasets: Vec<i64>,
    total: u32,
    seed: Option<u64>,
    description: String,
) -> anyhow::Result<ExitCode> {
    let d = client(conn)
        .combine(conn.request(pb::CombineRequest {
            name,
            dataset_ids: datasets,
            total,
            seed,
            description,
        })?)
        .await?
        .into_inner();
    if conn.json {
        println!("{}", dataset_json(&d));
    } else {
        let parts: Vec<String> = d
            .parts
            .iter()
            .map(|p| format!("{} of dataset {}", p.trajectories, p.dataset_id))
            .collect();
        println!(
            "dataset {} {:?}: {} trajectories ({})",
            d.id,
            d.name,
            d.trajectories,
            parts.join(", ")
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn generate(
    conn: &Conn,
    quality: String,
    count: u32,
    seed: u64,
    name: Option<String>,
) -> anyhow::Result<ExitCode> {
    let name = name.unwrap_or_else(|| format!("{quality}-{count}-s{seed}"));
    let request = pb::GenerateRequest {
        name,
        env: String::new(),
        quality,
        count,
        seed,
        description: String::new(),
    };
    let d = client(conn).generate(conn.request(request)?).await?.into_inner();
    if conn.json {
        println!("{}", dataset_json(&d));
    } else {
        println!(
            "dataset {} {:?}: {} trajectories, {} transitions, lengths {} to {}",
            d.id, d.name, d.trajectories, d.transitions, d.min_length, d.max_length
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn confidence_params(theta_n: Option<f64>, a: &ConfidenceArgs) -> pb::ConfidenceParams {
    pb::ConfidenceParams {
        theta_n_deg: theta_n,
        mu: a.mu,
        epsilon: a.epsilon,
        actuator_rule: a.actuator.clone(),
        actuator_weight: a.actuator_weight,
        actuator_radius: None,
    }
}

pub async fn score(
    conn: &Conn,
    dataset: i64,
    theta_n: Option<f64>,
    confidence: &ConfidenceArgs,
    plot: Option<&Path>,
    weights: bool,
) -> anyhow::Result<ExitCode> {
    let request = pb::ScoreRequest {
        dataset_id: dataset,
        params: Some(confidence_params(theta_n, confidence)),
        include_weights: weights || plot.is_some(),
    };
    let mut stream = client(conn).score(conn.request(request)?).await?.into_inner();
    let mut summary = None;
    let mut trajectories = Vec::new();
    while let Some(m) = stream.message().await? {
        match m.item {
            Some(pb::score_response::Item::Summary(s)) => summary = Some(s),
            Some(pb::score_response::Item::Weights(w)) => trajectories.push(w),
            None => {}
        }
    }
    let s = summary.context("ciqld sent no summary")?;
    let mut written = Vec::new();
    if let Some(dir) = plot {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let h = s.histogram.clone().unwrap_or_default();
        let histogram = dir.join("confidence_histogram.png");
        crate::plot::confidence_histogram(
            &histogram,
            &h,
            &format!(
                "dataset {dataset}: alpha {:.2}, noise {:.0}%",
                s.alpha,
                100.0 * s.noise_fraction
            ),
        )?;
        let paths = dir.join("confidence_trajectories.png");
        crate::plot::trajectories_by_confidence(
            &paths,
            &trajectories,
            &format!("dataset {dataset}: end-effector paths coloured by confidence"),
        )?;
        written = vec![histogram, paths];
    }
    let p = s.params.clone().unwrap_or_default();
    if conn.json {
        let mut out = json!({
            "run_id": s.run_id, "transitions": s.transitions, "alpha": s.alpha, "noise_fraction": s.noise_fraction,
            "histogram": histogram_json(s.histogram.as_ref()), "roc_auc": s.roc_auc,
            "params": { "theta_n_deg": p.theta_n_deg, "mu": p.mu, "actuator_rule": p.actuator_rule, "actuator_weight": p.actuator_weight },
            "plots": written,
        });
        if weights {
            out["weights"] = trajectories
                .iter()
                .map(|t| json!({ "index": t.index, "name": t.name, "weights": t.weights }))
                .collect();
        }
        println!("{out}");
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "dataset {dataset}: {} transitions scored (run {}), theta_n {} deg, mu {:.2}, actuator rule {}",
        s.transitions,
        s.run_id,
        p.theta_n_deg.unwrap_or_default(),
        p.mu.unwrap_or_default(),
        p.actuator_rule
    );
    println!("alpha (mean confidence)  {:.3}", s.alpha);
    println!("scored as noise (w = 0)  {:.1}%", 100.0 * s.noise_fraction);
    if let Some(auc) = s.roc_auc {
        println!("ROC AUC against labels   {auc:.3}");
    }
    if let Some(h) = &s.histogram {
        print_histogram(h, |lo, hi| format!("w {lo:.1} - {hi:<4.1} "), 7);
    }
    if weights {
        for t in &trajectories {
            let w: Vec<String> = t.weights.iter().map(|w| format!("{w:.3}")).collect();
            println!("{} {}", t.name, w.join(" "));
        }
    }
    for path in written {
        println!("wrote {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// A histogram as text: each bin's label, its count right-aligned in `count_width`, and a
/// bar of up to 40 `#` scaled to the fullest bin.
fn print_histogram(h: &pb::Histogram, label: impl Fn(f64, f64) -> String, count_width: usize) {
    let most = h.counts.iter().copied().max().unwrap_or(1).max(1);
    for (i, c) in h.counts.iter().enumerate() {
        println!(
            "  {}{c:>count_width$} {}",
            label(h.edges[i], h.edges[i + 1]),
            "#".repeat((40 * c / most) as usize)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datasets_are_named_after_their_files() {
        assert_eq!(name_of(Path::new("/x/better_30.obs.hdf5")), "better_30");
        assert_eq!(name_of(Path::new("my demos.h5")), "my_demos");
    }
}
