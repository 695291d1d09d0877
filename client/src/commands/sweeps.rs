//! sweep create|list|show|watch|hold|release|cancel|report.
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use ciql_proto::v1::{self as pb, sweeps_client::SweepsClient};
use serde_json::{Value, json};

use super::datasets::confidence_params;
use super::follow;
use super::jobs::{SettingsArgs, events, settings};
use crate::Conn;
use crate::output::{self, evaluation_json, percent, state_name, table};

#[derive(Debug, Subcommand)]
pub enum SweepCommand {
    /// A grid of jobs: algorithms x datasets x noise angles x seeds.
    Create(Box<SweepArgs>),
    /// Every sweep, newest first.
    List,
    /// One sweep and its jobs.
    Show { id: i64 },
    /// Follow a sweep until every job has ended (Ctrl-C detaches).
    Watch { id: i64 },
    /// Put every job of the sweep that has not ended on hold: queued ones wait, running ones
    /// stop at their next update with their run saved (`ciql hold` for each).
    Hold { id: i64 },
    /// Release the sweep's held jobs: each resumes from its saved run.
    Release { id: i64 },
    /// Cancel every job of the sweep that has not ended.
    Cancel { id: i64 },
    /// The paper's reports over the sweep: Table I, success against theta_n, alignment,
    /// completion time and table touches; writes report.md and the figures into --out.
    /// Several sweeps run with the same settings (a study extended by later sweeps with more
    /// seeds, datasets or learners) report as one: `ciql sweep report 2 3 5`.
    Report {
        /// One or more sweeps (at most 20) whose jobs ran alike; no cell may be in two of
        /// them, except as a failed or cancelled job.
        #[arg(required = true)]
        ids: Vec<i64>,
        /// Folder for report.md, success_vs_theta.png and alignment.png.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Args)]
pub struct SweepArgs {
    #[arg(long)]
    pub name: String,
    /// Algorithms, comma-separated.
    #[arg(long = "algorithms", value_delimiter = ',', required = true)]
    pub algorithms: Vec<String>,
    /// Dataset (or combination) ids, comma-separated: one job each.
    #[arg(long = "datasets", value_delimiter = ',', required = true)]
    pub datasets: Vec<i64>,
    /// Noise angles in degrees, comma-separated; default 60.
    #[arg(long = "theta-n", value_delimiter = ',')]
    pub theta_n: Vec<f64>,
    /// Seeds, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    #[command(flatten)]
    pub settings: SettingsArgs,
    /// Follow the sweep to its end.
    #[arg(long)]
    pub watch: bool,
}

fn client(conn: &Conn) -> SweepsClient<tonic::transport::Channel> {
    SweepsClient::new(conn.channel.clone()).max_decoding_message_size(64 << 20)
}

fn sweep_json(s: &pb::Sweep) -> Value {
    json!({
        "id": s.id, "name": s.name, "created_at": s.created_at, "finished": s.finished,
        "queued": s.queued, "running": s.running, "held": s.held, "succeeded": s.succeeded, "failed": s.failed, "cancelled": s.cancelled,
        "updates_left": s.updates_left, "updates_per_sec": s.updates_per_sec, "eta_s": s.eta_s,
        "jobs": s.jobs.iter().map(|j| json!({
            "job_id": j.job_id, "algorithm": j.algorithm, "dataset_id": j.dataset_id, "theta_n_deg": j.theta_n_deg, "seed": j.seed,
            "state": state_name(j.state), "held": j.held, "step": j.step, "updates": j.updates, "last_evaluation": evaluation_json(j.last_evaluation.as_ref()), "best_step": j.best_step, "best_tested": evaluation_json(j.best_tested.as_ref()), "policy_id": j.policy_id,
            "updates_per_sec": j.updates_per_sec, "eta_s": j.eta_s,
        })).collect::<Vec<_>>(),
    })
}

fn summary_line(s: &pb::Sweep) -> String {
    let held = if s.held > 0 { format!(" ({} held)", s.held) } else { String::new() };
    format!(
        "sweep {} {:?}: {} jobs: {} queued, {} running{held}, {} succeeded, {} failed, {} cancelled",
        s.id,
        s.name,
        s.jobs.len(),
        s.queued,
        s.running,
        s.succeeded,
        s.failed,
        s.cancelled
    )
}

fn print(conn: &Conn, s: &pb::Sweep) {
    if conn.json {
        println!("{}", sweep_json(s));
        return;
    }
    println!("{}", summary_line(s));
    let left = output::sweep_left(s);
    if !left.is_empty() {
        println!("{left}");
    }
    let rows = s
        .jobs
        .iter()
        .map(|j| {
            vec![
                j.job_id.to_string(),
                j.algorithm.clone(),
                j.dataset_id.to_string(),
                format!("{}", j.theta_n_deg),
                j.seed.to_string(),
                output::state_label(j.state, j.held).to_owned(),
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
                output::best(j.best_tested.as_ref(), j.best_step, None),
            ]
        })
        .collect();
    println!(
        "{}",
        table(
            &[
                "job",
                "algorithm",
                "dataset",
                "theta_n",
                "seed",
                "state",
                "step",
                "left",
                "last",
                "best (re-tested)"
            ],
            rows
        )
    );
}

pub async fn create(conn: &Conn, a: &SweepArgs) -> anyhow::Result<ExitCode> {
    let request = pb::CreateSweepRequest {
        name: a.name.clone(),
        algorithms: a.algorithms.clone(),
        dataset_ids: a.datasets.clone(),
        theta_n_deg: a.theta_n.clone(),
        seeds: a.seeds.clone(),
        settings: Some(settings(&a.settings)),
        confidence: Some(confidence_params(None, &a.settings.confidence)),
        env: a.settings.env.clone().unwrap_or_default(),
        device: a.settings.device.clone(),
    };
    let s = client(conn).create(conn.request(request)?).await?.into_inner();
    print(conn, &s);
    if a.watch { watch(conn, s.id).await } else { Ok(ExitCode::SUCCESS) }
}

pub async fn list(conn: &Conn) -> anyhow::Result<ExitCode> {
    let sweeps =
        client(conn).list(conn.request(pb::ListSweepsRequest {})?).await?.into_inner().sweeps;
    if conn.json {
        println!("{}", Value::Array(sweeps.iter().map(sweep_json).collect()));
    } else {
        let rows = sweeps
            .iter()
            .map(|s| {
                vec![
                    s.id.to_string(),
                    s.name.clone(),
                    s.jobs.len().to_string(),
                    s.running.to_string(),
                    s.succeeded.to_string(),
                    (s.failed + s.cancelled).to_string(),
                    s.eta_s.map_or("-".to_owned(), output::duration),
                    s.created_at.clone(),
                ]
            })
            .collect();
        println!(
            "{}",
            table(
                &[
                    "id",
                    "name",
                    "jobs",
                    "running",
                    "succeeded",
                    "failed or cancelled",
                    "left",
                    "created"
                ],
                rows
            )
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub async fn show(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    print(conn, &client(conn).get(conn.request(pb::GetSweepRequest { id })?).await?.into_inner());
    Ok(ExitCode::SUCCESS)
}

/// What `ciql sweep cancel|hold|release` asks of every job of the sweep.
#[derive(Debug, Clone, Copy)]
pub enum Action {
    Cancel,
    Hold,
    Release,
}

pub async fn act(conn: &Conn, id: i64, action: Action) -> anyhow::Result<ExitCode> {
    let request = conn.request(pb::GetSweepRequest { id })?;
    let mut c = client(conn);
    let s = match action {
        Action::Cancel => c.cancel(request).await?,
        Action::Hold => c.hold(request).await?,
        Action::Release => c.release(request).await?,
    };
    print(conn, &s.into_inner());
    Ok(ExitCode::SUCCESS)
}

/// Follows the sweep: one line per change, until every job has ended; Ctrl-C detaches.
pub async fn watch(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    let mut last = String::new();
    let open = || {
        let request = conn.request(pb::GetSweepRequest { id });
        async move { Ok(client(conn).watch(request?).await?.into_inner()) }
    };
    let handle = |s: pb::Sweep| {
        let line = summary_line(&s);
        if conn.json {
            println!("{}", sweep_json(&s));
        } else if line != last {
            println!("{line}");
        }
        last = line;
        s.finished.then_some(if s.failed == 0 && s.cancelled == 0 {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        })
    };
    let detached = || {
        eprintln!(
            "detached from sweep {id}; its jobs keep running (ciql sweep watch {id} follows it again)"
        )
    };
    follow(open, handle, |_| {}, detached).await
}

pub async fn report(conn: &Conn, ids: &[i64], out: Option<&Path>) -> anyhow::Result<ExitCode> {
    let request = pb::ReportSweepsRequest { ids: ids.to_vec() };
    let r = client(conn).report(conn.request(request)?).await?.into_inner();
    let mut written = Vec::new();
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let md = dir.join("report.md");
        std::fs::write(&md, &r.markdown).with_context(|| format!("writing {}", md.display()))?;
        let what = match ids {
            [id] => format!("sweep {id}"),
            _ => {
                format!("sweeps {}", ids.iter().map(i64::to_string).collect::<Vec<_>>().join(", "))
            }
        };
        let theta = dir.join("success_vs_theta.png");
        crate::plot::success_against_theta(
            &theta,
            &r.algorithms,
            &r.success_by_theta,
            &format!("{what}: grasp success against theta_n"),
        )?;
        let alignment = dir.join("alignment.png");
        crate::plot::alignment_by_algorithm(
            &alignment,
            &r.algorithms,
            &r.alignment,
            &r.algorithms_summary,
            &format!("{what}: recovered return against length"),
        )?;
        written = vec![md, theta, alignment];
        // One panel of learning curves per job, in the sweeps' and then the grid's order.
        let mut jobs = Vec::new();
        for &id in ids {
            let sweep =
                client(conn).get(conn.request(pb::GetSweepRequest { id })?).await?.into_inner();
            jobs.extend(sweep.jobs);
        }
        if jobs.len() > MAX_CURVE_PANELS {
            eprintln!(
                "curves_by_cell.png left out: the report has {} jobs, a figure draws at most {MAX_CURVE_PANELS} (ciql jobs --plot draws a chosen few)",
                jobs.len()
            );
            return print_report(conn, &r, &written);
        }
        let mut cells = Vec::with_capacity(jobs.len());
        for j in &jobs {
            let name = format!(
                "{} d{} t{} s{} (job {})",
                j.algorithm, j.dataset_id, j.theta_n_deg, j.seed, j.job_id
            );
            cells.push(crate::plot::Curves::from_events(&name, &events(conn, j.job_id).await?));
        }
        let curves = dir.join("curves_by_cell.png");
        crate::plot::success_by_cell(
            &curves,
            &cells,
            &format!("{what}: screening lift (line) and re-test grasp (95% intervals)"),
        )?;
        written.push(curves);
    }
    print_report(conn, &r, &written)
}

/// Jobs a sweep's curve figure draws, at most (an 8 x 8 grid).
const MAX_CURVE_PANELS: usize = 64;

fn print_report(
    conn: &Conn,
    r: &pb::SweepReport,
    written: &[std::path::PathBuf],
) -> anyhow::Result<ExitCode> {
    if conn.json {
        let cell = |s: &pb::Stat| {
            let rate = s.episodes > 0;
            json!({
                "mean": s.mean, "std": s.std, "n": s.n,
                "successes": rate.then_some(s.successes), "episodes": rate.then_some(s.episodes),
                "ci95": rate.then_some([s.ci95_low, s.ci95_high]),
            })
        };
        let stat = |s: &Option<pb::Stat>| s.as_ref().map_or(Value::Null, cell);
        let rows = |t: &[pb::TableRow]| {
            t.iter().map(|row| json!({ "key": row.key, "cells": row.cells.iter().map(cell).collect::<Vec<_>>() })).collect::<Vec<_>>()
        };
        println!(
            "{}",
            json!({
                "sweep_id": r.sweep_id, "sweep_ids": r.sweep_ids, "algorithms": r.algorithms, "jobs_counted": r.jobs_counted, "jobs_left_out": r.jobs_left_out,
                "success_by_dataset": rows(&r.success_by_dataset), "success_by_theta": rows(&r.success_by_theta),
                "algorithms_summary": r.algorithms_summary.iter().map(|s| json!({
                    "algorithm": s.algorithm, "pearson_return_length": s.pearson_return_length, "completion_steps": stat(&s.completion_steps),
                    "table_touches": stat(&s.table_touches), "grasp_success": stat(&s.grasp_success), "lift_success": stat(&s.lift_success),
                })).collect::<Vec<_>>(),
                "markdown": r.markdown, "files": written,
            })
        );
    } else {
        println!("{}", r.markdown);
        for path in written {
            println!("wrote {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
