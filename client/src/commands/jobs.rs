//! train, jobs, job, watch, cancel, hold, release.
use clap::Args;
use std::path::Path;
use std::process::ExitCode;

use ciql_proto::v1::{self as pb, jobs_client::JobsClient};
use pb::job_event::Body;

use super::datasets::ConfidenceArgs;
use super::datasets::confidence_params;
use crate::output::{self, job_json, percent, state_from_name, state_name, table};
use crate::{Conn, plot};

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// iq-learn, iq-learn-filter, ciql-e or ciql-a.
    #[arg(long)]
    pub algorithm: String,
    /// Dataset ids, concatenated in order.
    #[arg(long = "dataset", required = true)]
    pub datasets: Vec<i64>,
    /// Job name; default: the algorithm (with -sSEED for several seeds).
    #[arg(long)]
    pub name: Option<String>,
    /// Seeds, one job each (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    /// Noise angle theta_n, degrees, in (0, 180]; default 60.
    #[arg(long)]
    pub theta_n: Option<f64>,
    #[command(flatten)]
    pub settings: SettingsArgs,
    /// Follow the (first) job to its end.
    #[arg(long)]
    pub watch: bool,
}

/// Training settings shared by `train` and `sweep create`; unset ones take the preset's.
#[derive(Debug, Args)]
pub struct SettingsArgs {
    /// The environment; default: the datasets'.
    #[arg(long)]
    pub env: Option<String>,
    /// default (batch 256, lr 3e-5 falling linearly to 3e-6 by update 60 000 and held there,
    /// alpha 1e-3), paper (all the authors' run settings: batch 1024, lr 5e-6, 500 000
    /// updates, re-test on 10 test seeds) or iq-learn (IQ-Learn's MuJoCo settings: critic lr
    /// 3e-4, actor lr 3e-5, alpha 1e-2).
    #[arg(long, default_value = "default")]
    pub preset: String,
    /// Updates (the budget).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Expert and agent batch size each.
    #[arg(long)]
    pub batch: Option<u32>,
    /// Hidden layer widths, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub hidden: Vec<u32>,
    #[arg(long)]
    pub critic_lr: Option<f64>,
    #[arg(long)]
    pub actor_lr: Option<f64>,
    /// Two Q networks, V(s) and V(s') from their minimum (default: one, as the paper).
    #[arg(long)]
    pub twin_critic: bool,
    /// The entropy temperature alpha_ent.
    #[arg(long)]
    pub alpha_ent: Option<f64>,
    /// The rate of a Polyak-averaged copy of the actor (0: none); with it, screening, the
    /// re-test and serving act with the average.
    #[arg(long)]
    pub actor_polyak: Option<f64>,
    /// The actor steps once every N critic updates (default 1).
    #[arg(long)]
    pub actor_every: Option<u32>,
    /// beta of a confidence-weighted behaviour-cloning term on the actor (TD3+BC's form).
    #[arg(long)]
    pub bc_weight: Option<f64>,
    /// lambda of a gradient penalty on the critic between expert and agent samples.
    #[arg(long)]
    pub grad_penalty: Option<f64>,
    /// Weight of a chi-square term at the current policy's actions.
    #[arg(long)]
    pub policy_chi2: Option<f64>,
    /// Bound Q to +-1/(1-gamma): Q = B tanh(q / B).
    #[arg(long)]
    pub bounded_q: bool,
    /// Normalise observations by the expert set's mean and std (stored with checkpoints).
    #[arg(long)]
    pub obs_norm: bool,
    /// Both learning rates fall linearly to this fraction of theirs (1: constant; default 0.1)
    /// by update --lr-decay-updates.
    #[arg(long)]
    pub lr_end_factor: Option<f64>,
    /// The update by which the rates reach --lr-end-factor and stay there, or the last where
    /// the run is shorter (0: the last update; default preset 60000, the others 0).
    #[arg(long)]
    pub lr_decay_updates: Option<u64>,
    /// Environment steps before the first update.
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Who takes the warm-up steps: initial (the untrained policy; default) or random.
    #[arg(long)]
    pub warmup_policy: Option<String>,
    /// Draw agent batches with replacement (default: without, as the authors' runs).
    #[arg(long)]
    pub agent_batches_with_replacement: bool,
    /// Initial weights: orthogonal (default) or torch-default.
    #[arg(long)]
    pub init: Option<String>,
    /// CIQL-E's chi-square term: squared (default, the authors' code) or linear (Eq. 9).
    #[arg(long)]
    pub ciqle_chi2: Option<String>,
    /// IQ-Learn(filter): authors (default: lambda 1, weights 0 / 1 / actuator) or binary.
    #[arg(long)]
    pub filter: Option<String>,
    /// Screen every N updates (default 1000; 0: never): a 10-episode evaluation that ranks
    /// checkpoints for the re-test.
    #[arg(long)]
    pub screen_every: Option<u64>,
    /// Screening episodes (default 10).
    #[arg(long)]
    pub screen_episodes: Option<u32>,
    /// Screening episode length (default 200).
    #[arg(long)]
    pub screen_horizon: Option<u32>,
    /// Screened checkpoints kept for the re-test (default 5).
    #[arg(long)]
    pub keep_top: Option<u32>,
    /// Stop the updates once N have passed without a better screening (by lift, then
    /// grasp), then re-test as at the end of the budget (default 0: run every update).
    #[arg(long)]
    pub patience: Option<u64>,
    /// Re-test episodes per test seed at the end (default 100; 0: no re-test).
    #[arg(long)]
    pub test_episodes: Option<u32>,
    /// Test seeds of the re-test (default 2; the paper: 10).
    #[arg(long)]
    pub test_seeds: Option<u32>,
    /// Re-test episode length (default 500).
    #[arg(long)]
    pub test_horizon: Option<u32>,
    /// Save the whole run every N updates (for resuming after a restart).
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// A progress event every N updates.
    #[arg(long)]
    pub report_every: Option<u64>,
    /// The update's matmuls: auto (bf16 where the server's CPU has AMX-BF16 or AVX512-BF16),
    /// fp32 or bf16.
    #[arg(long)]
    pub precision: Option<String>,
    /// Step the environment after each update instead of beside it.
    #[arg(long)]
    pub no_overlap: bool,
    #[command(flatten)]
    pub confidence: ConfidenceArgs,
    /// cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub(super) fn client(conn: &Conn) -> JobsClient<tonic::transport::Channel> {
    JobsClient::new(conn.channel.clone())
}

/// The settings of `train` and `sweep create` as the request's message.
pub fn settings(a: &SettingsArgs) -> pb::TrainSettings {
    pb::TrainSettings {
        preset: a.preset.clone(),
        updates: a.updates,
        batch: a.batch,
        hidden: a.hidden.clone(),
        critic_lr: a.critic_lr,
        actor_lr: a.actor_lr,
        lr_end_factor: a.lr_end_factor,
        lr_decay_updates: a.lr_decay_updates,
        warmup_steps: a.warmup,
        warmup_policy: a.warmup_policy.clone().unwrap_or_default(),
        distinct_agent_batches: a.agent_batches_with_replacement.then_some(false),
        init: a.init.clone().unwrap_or_default(),
        ciqle_chi2: a.ciqle_chi2.clone().unwrap_or_default(),
        filter: a.filter.clone().unwrap_or_default(),
        screen_every: a.screen_every,
        screen_episodes: a.screen_episodes,
        screen_horizon: a.screen_horizon,
        keep_top: a.keep_top,
        patience: a.patience,
        test_episodes: a.test_episodes,
        test_seeds: a.test_seeds,
        test_horizon: a.test_horizon,
        checkpoint_every: a.checkpoint_every,
        report_every: a.report_every,
        precision: a.precision.clone().unwrap_or_default(),
        overlap: a.no_overlap.then_some(false),
        twin_critic: a.twin_critic.then_some(true),
        alpha_ent: a.alpha_ent,
        actor_polyak: a.actor_polyak,
        actor_every: a.actor_every,
        bc_weight: a.bc_weight,
        grad_penalty: a.grad_penalty,
        policy_chi2: a.policy_chi2,
        bounded_q: a.bounded_q.then_some(true),
        obs_norm: a.obs_norm.then_some(true),
        ..Default::default()
    }
}

pub async fn train(conn: &Conn, a: &TrainArgs) -> anyhow::Result<ExitCode> {
    let request = pb::CreateJobRequest {
        name: a.name.clone().unwrap_or_default(),
        algorithm: a.algorithm.clone(),
        dataset_ids: a.datasets.clone(),
        env: a.settings.env.clone().unwrap_or_default(),
        settings: Some(settings(&a.settings)),
        confidence: Some(confidence_params(a.theta_n, &a.settings.confidence)),
        seeds: a.seeds.clone(),
        device: a.settings.device.clone(),
    };
    let jobs = client(conn).create(conn.request(request)?).await?.into_inner().jobs;
    if conn.json && !a.watch {
        println!("{}", serde_json::Value::Array(jobs.iter().map(job_json).collect()));
    } else if !conn.json {
        for j in &jobs {
            println!(
                "job {} {:?} queued: {} on datasets {:?}, seed {}, {} updates",
                j.id, j.name, j.algorithm, j.dataset_ids, j.seed, j.updates
            );
        }
    }
    match (a.watch, jobs.first()) {
        (true, Some(first)) => super::watch::watch(conn, first.id).await,
        _ => Ok(ExitCode::SUCCESS),
    }
}

/// The columns of [`job_rows`]. `left`: a running job's time to its last update at the
/// attempt's rate so far.
const JOB_COLUMNS: &[&str] = &[
    "id",
    "name",
    "state",
    "algorithm",
    "datasets",
    "seed",
    "step",
    "left",
    "success",
    "best",
    "policy",
];

fn job_rows(jobs: &[pb::Job]) -> Vec<Vec<String>> {
    jobs.iter()
        .map(|j| {
            vec![
                j.id.to_string(),
                j.name.clone(),
                output::state_label(j.state, j.held).to_owned(),
                j.algorithm.clone(),
                format!("{:?}", j.dataset_ids),
                j.seed.to_string(),
                output::steps(j.step, j.updates, j.stopped_early_at),
                output::time_left(
                    j.state,
                    j.step,
                    j.stopped_early_at.unwrap_or(j.updates),
                    j.updates_per_sec,
                    j.eta_s,
                ),
                j.last_evaluation
                    .as_ref()
                    .map_or("-".to_owned(), |e| percent(e.grasp_success_rate)),
                output::best(j.best_tested.as_ref(), j.best_step, j.best_grasp_success_rate),
                if j.policy_id > 0 { j.policy_id.to_string() } else { "-".to_owned() },
            ]
        })
        .collect()
}

/// Which jobs `ciql jobs` lists.
pub struct Filter {
    pub states: Vec<String>,
    pub algorithm: Option<String>,
    pub dataset: Option<i64>,
    pub limit: u32,
    /// Only these jobs, in this order (the other filters then apply to them).
    pub ids: Vec<i64>,
}

pub async fn list(conn: &Conn, f: &Filter, plot: Option<&Path>) -> anyhow::Result<ExitCode> {
    let states = f
        .states
        .iter()
        .map(|s| state_from_name(s).map(i32::from))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let jobs = if f.ids.is_empty() {
        let request = pb::ListJobsRequest {
            states,
            algorithm: f.algorithm.clone().unwrap_or_default(),
            dataset_id: f.dataset.unwrap_or(0),
            limit: f.limit,
        };
        client(conn).list(conn.request(request)?).await?.into_inner().jobs
    } else {
        let mut jobs = Vec::with_capacity(f.ids.len());
        for &id in &f.ids {
            let j = client(conn).get(conn.request(pb::GetJobRequest { id })?).await?.into_inner();
            let wanted = (states.is_empty() || states.contains(&j.state))
                && f.algorithm.as_ref().is_none_or(|a| *a == j.algorithm)
                && f.dataset.is_none_or(|d| j.dataset_ids.contains(&d));
            if wanted {
                jobs.push(j);
            }
        }
        jobs
    };
    if let Some(path) = plot {
        if jobs.len() > MAX_PLOTTED_JOBS {
            anyhow::bail!(
                "--plot draws at most {MAX_PLOTTED_JOBS} jobs and {} are listed; narrow the list with --limit, --state, --algorithm or --dataset",
                jobs.len()
            );
        }
        let mut curves = Vec::with_capacity(jobs.len());
        for j in &jobs {
            curves.push(plot::Curves::from_events(&label(j), &events(conn, j.id).await?));
        }
        plot::learning_curves(path, &curves, "learning curves")?;
        wrote(conn, path);
    }
    if conn.json {
        println!("{}", serde_json::Value::Array(jobs.iter().map(job_json).collect()));
    } else {
        println!("{}", table(JOB_COLUMNS, job_rows(&jobs)));
    }
    Ok(ExitCode::SUCCESS)
}

/// Jobs one learning-curve figure draws, at most (beyond that the colours repeat).
const MAX_PLOTTED_JOBS: usize = 12;

/// Says where a figure went: on stderr under --json, which keeps stdout one JSON value.
fn wrote(conn: &Conn, path: &Path) {
    if conn.json {
        eprintln!("wrote {}", path.display());
    } else {
        println!("wrote {}", path.display());
    }
}

/// A job's name in a figure's legend.
fn label(j: &pb::Job) -> String {
    format!("{} {}", j.id, if j.name.is_empty() { &j.algorithm } else { &j.name })
}

/// Every event job `id` has stored so far (a running job's too): its Watch stream read up to
/// the `last_seq` of the snapshot it starts with.
pub async fn events(conn: &Conn, id: i64) -> anyhow::Result<Vec<pb::JobEvent>> {
    let request = conn.request(pb::WatchJobRequest { id, after_seq: 0 })?;
    let mut stream = client(conn).watch(request).await?.into_inner();
    let mut last = None;
    let mut events = Vec::new();
    while let Some(e) = stream.message().await? {
        match (&e.body, last) {
            (Some(Body::Snapshot(j)), _) => last = Some(j.last_seq),
            (_, Some(_)) => events.push(e),
            (_, None) => anyhow::bail!("job {id}: the stream did not start with the job"),
        }
        if last.is_some_and(|l| events.last().map_or(0, |e| e.seq) >= l) {
            break;
        }
    }
    Ok(events)
}

pub async fn show(conn: &Conn, id: i64, plot: Option<&Path>) -> anyhow::Result<ExitCode> {
    let j = client(conn).get(conn.request(pb::GetJobRequest { id })?).await?.into_inner();
    if let Some(path) = plot {
        let curves = plot::Curves::from_events(&label(&j), &events(conn, id).await?);
        let title = format!("job {} ({}, {})", j.id, j.algorithm, state_name(j.state));
        plot::learning_curves(path, &[curves], &title)?;
        wrote(conn, path);
    }
    if conn.json {
        println!("{}", job_json(&j));
    } else {
        println!("{}", table(JOB_COLUMNS, job_rows(std::slice::from_ref(&j))));
        if !j.message.is_empty() {
            println!("message: {}", j.message);
        }
        if !j.worker.is_empty() {
            println!("worker: {} (attempt {})", j.worker, j.attempts);
        }
        println!("settings: {}", j.config_json);
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn cancel(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    let j = client(conn).cancel(conn.request(pb::CancelJobRequest { id })?).await?.into_inner();
    if conn.json {
        println!("{}", job_json(&j));
    } else if j.state == i32::from(pb::JobState::Cancelled) {
        println!("job {id} cancelled");
    } else {
        println!("job {id}: cancel requested; it stops at its next update");
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn hold(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    let j = client(conn).hold(conn.request(pb::HoldJobRequest { id })?).await?.into_inner();
    if conn.json {
        println!("{}", job_json(&j));
    } else if j.state == i32::from(pb::JobState::Running) {
        println!(
            "job {id}: hold requested; it stops at its next update with its run saved, then waits until `ciql release {id}`"
        );
    } else {
        println!("job {id} held at update {}: it waits until `ciql release {id}`", j.step);
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn release(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    let j = client(conn).release(conn.request(pb::ReleaseJobRequest { id })?).await?.into_inner();
    if conn.json {
        println!("{}", job_json(&j));
    } else if j.state == i32::from(pb::JobState::Running) {
        println!("job {id} released before it stopped: it runs on");
    } else {
        println!("job {id} released: back in the queue, it resumes from its saved run");
    }
    Ok(ExitCode::SUCCESS)
}
