//! train, jobs, job, watch, cancel, hold, release.
use std::path::Path;
use std::process::ExitCode;

use ciql_proto::v1::{self as pb, jobs_client::JobsClient};
use pb::job_event::Body;

use super::datasets::confidence_params;
use crate::output::{self, event_json, job_json, percent, state_from_name, state_name, table};
use crate::{Conn, SettingsArgs, TrainArgs, plot};

fn client(conn: &Conn) -> JobsClient<tonic::transport::Channel> {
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
        (true, Some(first)) => watch(conn, first.id).await,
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

/// A line above the progress bar, or on stdout where there is no bar (not a terminal).
fn say(bar: &indicatif::ProgressBar, json: bool, line: String) {
    if json {
        return;
    }
    if bar.is_hidden() {
        println!("{line}");
    } else {
        bar.println(line);
    }
}

/// Follows job `id` until it ends, reconnecting (from the last event seen) if the server
/// goes away for a while. Ctrl-C detaches.
pub async fn watch(conn: &Conn, id: i64) -> anyhow::Result<ExitCode> {
    let bar =
        if conn.json { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(0) };
    let mut reported_tenth = None;
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg}")
            .expect("template")
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("job {id}"));
    let last_seq = std::cell::Cell::new(0i64);
    let mut last_success = String::from("-");
    let open = || {
        let request = conn.request(pb::WatchJobRequest { id, after_seq: last_seq.get() });
        async move { Ok(client(conn).watch(request?).await?.into_inner()) }
    };
    let handle = |event: pb::JobEvent| {
        if event.seq > 0 {
            last_seq.set(event.seq);
        }
        if conn.json {
            println!("{}", event_json(&event));
        }
        match &event.body {
            Some(Body::Snapshot(j)) => {
                bar.set_length(j.stopped_early_at.unwrap_or(j.updates));
                bar.set_position(j.step);
                if let Some(e) = &j.last_evaluation {
                    last_success = percent(e.grasp_success_rate);
                }
                bar.set_message(output::state_label(j.state, j.held));
            }
            Some(Body::Started(s)) => {
                let on =
                    if s.worker.is_empty() { String::new() } else { format!(" on {}", s.worker) };
                let how = if s.precision.is_empty() {
                    on
                } else {
                    format!(
                        "{on} ({}, {} libtorch threads{})",
                        s.precision,
                        s.threads,
                        if s.overlap { ", env beside the update" } else { "" }
                    )
                };
                if s.resumed_from_step > 0 {
                    say(
                        &bar,
                        conn.json,
                        format!(
                            "attempt {}: resumed from update {}{how}",
                            s.attempt, s.resumed_from_step
                        ),
                    );
                } else if !how.is_empty() {
                    say(&bar, conn.json, format!("attempt {}: started{how}", s.attempt));
                }
            }
            Some(Body::Progress(p)) => {
                bar.set_length(p.updates);
                bar.set_position(p.step);
                let l = p.losses.unwrap_or_default();
                let line = format!(
                    "critic {:.3} actor {:.3} | Q {:.1}/{:.1} r {:.2}/{:.2} log std {:.2} (expert/agent) | {:.0} updates/s, {} left | success {last_success}",
                    l.critic_loss,
                    l.actor_loss,
                    l.q_expert,
                    l.q_agent,
                    l.reward_expert,
                    l.reward_agent,
                    l.log_std,
                    p.updates_per_sec,
                    output::duration(p.eta_s)
                );
                // Without a terminal, one line per tenth of the budget.
                let tenth = 10 * p.step / p.updates.max(1);
                if bar.is_hidden() && reported_tenth != Some(tenth) {
                    reported_tenth = Some(tenth);
                    say(
                        &bar,
                        conn.json,
                        format!("job {id} update {}/{}: {line}", p.step, p.updates),
                    );
                }
                bar.set_message(line);
            }
            Some(Body::Evaluated(v)) => {
                let e = v.evaluation.unwrap_or_default();
                last_success = percent(e.grasp_success_rate);
                say(
                    &bar,
                    conn.json,
                    format!(
                        "update {}: grasp success {}, lift {}, mean length {:.0}, table touches {:.1}",
                        v.step,
                        output::grasp(&e),
                        output::lift(&e),
                        e.mean_episode_length,
                        e.mean_table_touches
                    ),
                );
            }
            Some(Body::Screened(v)) => {
                let e = v.evaluation.unwrap_or_default();
                last_success = format!("screened {}", percent(e.lift_success_rate));
                if v.kept {
                    say(
                        &bar,
                        conn.json,
                        format!(
                            "update {}: screening lift {}, grasp {}: kept",
                            v.step,
                            output::lift(&e),
                            output::grasp(&e)
                        ),
                    );
                }
            }
            Some(Body::Tested(t)) => {
                let e = t.evaluation.unwrap_or_default();
                let seeds: Vec<String> =
                    t.seeds.iter().map(|s| percent(s.grasp_success_rate)).collect();
                say(
                    &bar,
                    conn.json,
                    format!(
                        "re-test of update {}{}: grasp {}, lift {}, mean length {:.0}, table touches {:.1} (grasp per test seed: {})",
                        t.step,
                        if t.last { " (last)" } else { "" },
                        output::grasp(&e),
                        output::lift(&e),
                        e.mean_episode_length,
                        e.mean_table_touches,
                        seeds.join(", ")
                    ),
                );
            }
            Some(Body::StoppedEarly(s)) => {
                bar.set_length(s.step);
                say(&bar, conn.json, output::stopped_early(s));
            }
            Some(Body::Checkpoint(c)) if c.kind == "best" => {
                say(&bar, conn.json, format!("best: the checkpoint of update {}", c.step))
            }
            Some(Body::Checkpoint(_)) => {}
            Some(Body::Held(h)) => {
                let line = format!(
                    "held at update {} (its run is saved): it waits until `ciql release {id}`",
                    h.step
                );
                bar.set_message("held");
                say(&bar, conn.json, line);
            }
            Some(Body::Unreadable(u)) => {
                say(&bar, conn.json, format!("event {} cannot be read: {}", event.seq, u.reason))
            }
            Some(Body::Released(_)) => {
                bar.set_message("queued");
                say(&bar, conn.json, "released: back in the queue".to_owned());
            }
            Some(Body::Finished(f)) => {
                bar.finish_and_clear();
                let state = state_name(f.state);
                if !conn.json {
                    let policy = if f.policy_id > 0 {
                        format!("; policy {}", f.policy_id)
                    } else {
                        String::new()
                    };
                    let why = if f.message.is_empty() {
                        String::new()
                    } else {
                        format!(": {}", f.message)
                    };
                    println!("job {id} {state}{why}{policy}");
                }
                return Some(if f.state == i32::from(pb::JobState::Succeeded) {
                    ExitCode::SUCCESS
                } else {
                    ExitCode::FAILURE
                });
            }
            None => {}
        }
        None
    };
    let lost = |s: &tonic::Status| {
        say(
            &bar,
            conn.json,
            format!(
                "connection to ciqld lost ({}); reconnecting from event {}",
                s.message(),
                last_seq.get()
            ),
        )
    };
    let detached = || {
        bar.abandon();
        eprintln!("detached from job {id}; it keeps running (ciql watch {id} follows it again)");
    };
    super::follow(open, handle, lost, detached).await
}
