//! The dashboard's pages, rendered on the server: jobs, a job, datasets, a dataset, sweeps,
//! a sweep, policies, a policy. Numbers are formatted by the same functions as the CLI's
//! tables (crate::output); the charts are drawn in the browser from the JSON endpoints of
//! [`super::live`].
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{Html, IntoResponse, Response};
use ciql_proto::v1 as pb;
use maud::{DOCTYPE, Markup, PreEscaped, html};

use super::{Token, Ui, UiError, UiResult, live};
use crate::output;

/// Jobs a page lists at most (ListJobs takes up to 10 000; a page of more is no use).
const MAX_JOBS: u32 = 1000;
/// Trajectories a dataset page shows at once.
pub const TRAJECTORIES_PER_PAGE: usize = 10;
/// Events a job page lists (the newest).
const EVENTS_SHOWN: usize = 200;

fn layout(title: &str, page: &str, body: Markup) -> Html<String> {
    Html(
        html! {
            (DOCTYPE)
            html lang="en" {
                head {
                    meta charset="utf-8";
                    meta name="viewport" content="width=device-width, initial-scale=1";
                    title { (title) " · ciql" }
                    link rel="stylesheet" href="/assets/uPlot.min.css";
                    link rel="stylesheet" href="/assets/style.css";
                    script src="/assets/uPlot.iife.min.js" {}
                    script src="/assets/app.js" defer {}
                }
                body data-page=(page) {
                    nav {
                        strong { "ciql" }
                        a href="/jobs" class=[(page == "jobs" || page == "job").then_some("here")] { "Jobs" }
                        a href="/datasets" class=[page.starts_with("dataset").then_some("here")] { "Datasets" }
                        a href="/sweeps" class=[page.starts_with("sweep").then_some("here")] { "Sweeps" }
                        a href="/policies" class=[page.starts_with("polic").then_some("here")] { "Policies" }
                        span.grow {}
                        span #live.muted {}
                        a href="/logout" { "Log out" }
                    }
                    main { (body) }
                }
            }
        }
        .into_string(),
    )
}

pub async fn asset(Path(name): Path<String>) -> Response {
    let (kind, body): (&str, &'static str) = match name.as_str() {
        "app.js" => ("text/javascript", include_str!("../../ui/app.js")),
        "style.css" => ("text/css", include_str!("../../ui/style.css")),
        "uPlot.iife.min.js" => {
            ("text/javascript", include_str!("../../ui/vendor/uplot-1.6.32/uPlot.iife.min.js"))
        }
        "uPlot.min.css" => ("text/css", include_str!("../../ui/vendor/uplot-1.6.32/uPlot.min.css")),
        _ => {
            return UiError::Status(tonic::Status::not_found(format!("no asset {name:?}")))
                .into_response();
        }
    };
    let kind = format!("{kind}; charset=utf-8");
    (
        [(header::CONTENT_TYPE, kind), (header::CACHE_CONTROL, "private, max-age=300".to_owned())],
        body,
    )
        .into_response()
}

// ----- jobs -----

#[derive(serde::Deserialize, Default)]
pub struct JobsQuery {
    /// One state's jobs only.
    pub state: Option<String>,
    pub limit: Option<u32>,
}

impl JobsQuery {
    pub fn request(&self) -> UiResult<pb::ListJobsRequest> {
        let states = match self.state.as_deref().filter(|s| !s.is_empty()) {
            Some(s) => vec![i32::from(
                output::state_from_name(s)
                    .map_err(|e| UiError::BadRequest(e.to_string().replace("--state", "state")))?,
            )],
            None => vec![],
        };
        let limit = self.limit.unwrap_or(100);
        if limit == 0 || limit > MAX_JOBS {
            return Err(UiError::BadRequest(format!("limit {limit}: expected 1 to {MAX_JOBS}")));
        }
        Ok(pb::ListJobsRequest { states, limit, ..Default::default() })
    }
}

pub async fn jobs(
    State(ui): State<Ui>,
    token: Token,
    Query(q): Query<JobsQuery>,
) -> UiResult<Html<String>> {
    let request = q.request()?;
    let mut client = pb::jobs_client::JobsClient::new(ui.channel());
    let jobs = client.list(token.request(request.clone())?).await?.into_inner().jobs;
    let limit = request.limit;
    let states = ["queued", "running", "succeeded", "failed", "cancelled"];
    let here = q.state.as_deref().unwrap_or("");
    Ok(layout(
        "Jobs",
        "jobs",
        html! {
            h1 { "Jobs" }
            p.filters {
                a href="/jobs" class=[here.is_empty().then_some("here")] { "all" }
                @for s in states {
                    a href={ "/jobs?state=" (s) } class=[(here == s).then_some("here")] { (s) }
                }
                span.muted { " newest " (jobs.len()) " (at most " (limit) "), live" }
            }
            table #jobs data-state=(here) data-limit=(limit) {
                thead { tr {
                    th { "id" } th { "name" } th { "state" } th { "algorithm" } th { "datasets" }
                    th { "seed" } th { "step" } th { "rate" } th { "left" } th { "best re-tested" }
                    th { "worker" } th { "policy" } th {}
                } }
                tbody { @for j in &jobs { (job_row(j)) } }
            }
        },
    ))
}

/// Whether a job in `state` has ended (its events no longer change).
pub fn finished(state: i32) -> bool {
    matches!(
        pb::JobState::try_from(state),
        Ok(pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled)
    )
}

/// The buttons that change a job: cancel while it has not ended, hold while it runs or
/// waits, release while held.
fn job_actions(j: &pb::Job) -> Markup {
    html! {
        @if !finished(j.state) && !j.cancel_requested {
            @if j.held {
                button.act data-job=(j.id) data-action="release" { "release" }
            } @else {
                button.act data-job=(j.id) data-action="hold" { "hold" }
            }
            button.act.danger data-job=(j.id) data-action="cancel" { "cancel" }
        }
    }
}

fn rate(j: &pb::Job) -> String {
    j.updates_per_sec.map_or("-".to_owned(), |r| format!("{r:.0}/s"))
}

/// One row of the jobs table (also what the live stream sends when a job changes).
pub fn job_row(j: &pb::Job) -> Markup {
    let state = output::state_label(j.state, j.held);
    let end = j.stopped_early_at.unwrap_or(j.updates);
    html! {
        tr id={ "job-" (j.id) } data-job=(j.id) {
            td { a href={ "/jobs/" (j.id) } { (j.id) } }
            td.name { (j.name) }
            td.state { span class={ "badge " (state) } { (state) } }
            td { (j.algorithm) }
            td { (format!("{:?}", j.dataset_ids)) }
            td { (j.seed) }
            td.step {
                span.steps { (output::steps(j.step, j.updates, j.stopped_early_at)) }
                progress max=(end.max(1)) value=(j.step.min(end)) {}
            }
            td.rate { (rate(j)) }
            td.left { (output::time_left(j.state, j.step, end, j.updates_per_sec, j.eta_s)) }
            td.best { (output::best(j.best_tested.as_ref(), j.best_step, j.best_grasp_success_rate)) }
            td { (j.worker) }
            td { @if j.policy_id > 0 { a href={ "/policies/" (j.policy_id) } { (j.policy_id) } } }
            td.actions { (job_actions(j)) }
        }
    }
}

/// The head of a job's page (also sent by its live stream as the job changes).
pub fn job_summary(j: &pb::Job) -> Markup {
    let state = output::state_label(j.state, j.held);
    let end = j.stopped_early_at.unwrap_or(j.updates);
    html! {
        dl.summary {
            dt { "state" } dd.state { span class={ "badge " (state) } { (state) } @if !j.message.is_empty() { " " (j.message) } }
            dt { "step" } dd.step { span.steps { (output::steps(j.step, j.updates, j.stopped_early_at)) } progress max=(end.max(1)) value=(j.step.min(end)) {} }
            dt { "rate, left" } dd { (rate(j)) ", " (output::time_left(j.state, j.step, end, j.updates_per_sec, j.eta_s)) }
            dt { "best re-tested" } dd.best { (output::best(j.best_tested.as_ref(), j.best_step, j.best_grasp_success_rate)) }
            @if let Some(e) = &j.best_tested { dt { "its lift" } dd { (output::lift(e)) } }
            @if let Some(e) = &j.last_evaluation { dt { "last screening" } dd { "grasp " (output::grasp(e)) ", lift " (output::lift(e)) } }
            dt { "algorithm, env" } dd { (j.algorithm) ", " (j.env) }
            dt { "datasets, seed" } dd { @for d in &j.dataset_ids { a href={ "/datasets/" (d) } { (d) } " " } ", seed " (j.seed) }
            dt { "worker, attempts" } dd { (j.worker) ", " (j.attempts) }
            dt { "created, started, finished" } dd { (j.created_at) ", " (j.started_at) ", " (j.finished_at) }
            @if j.policy_id > 0 { dt { "policy" } dd { a href={ "/policies/" (j.policy_id) } { "policy " (j.policy_id) } } }
            dt {} dd.actions { (job_actions(j)) }
        }
    }
}

pub async fn job(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
) -> UiResult<Html<String>> {
    let (job, events) = live::events_so_far(&ui, &token, id).await?;
    let policy = if job.policy_id > 0 {
        let mut policies = pb::policies_client::PoliciesClient::new(ui.channel());
        Some(
            policies
                .get(token.request(pb::GetPolicyRequest { id: job.policy_id })?)
                .await?
                .into_inner(),
        )
    } else {
        None
    };
    let tests: Vec<&pb::JobTested> = events
        .iter()
        .filter_map(|e| match &e.body {
            Some(pb::job_event::Body::Tested(t)) => Some(t),
            _ => None,
        })
        .collect();
    let config = serde_json::from_str::<serde_json::Value>(&job.config_json)
        .and_then(|v| serde_json::to_string_pretty(&v))
        .unwrap_or_else(|_| job.config_json.clone());
    Ok(layout(
        &format!("Job {id}"),
        "job",
        html! {
            h1 { "Job " (id) " " small { (job.name) } }
            div #job-summary data-job=(id) data-last-seq=(job.last_seq) { (job_summary(&job)) }
            h2 { "Learning curves" }
            p.muted { "Losses and the critic's terms, the diagnostics (mean Q and the implied reward r = Q - γV(s') on the expert and agent halves, the policy's log std, gradient norms), and success: screening (lift) and re-tests (grasp) with 95% Wilson intervals. Live while the job runs." }
            div #charts.charts data-job=(id) {}
            h2 { "Checkpoints" }
            @if tests.is_empty() { p.muted { "No re-test yet: the kept checkpoints are re-tested once the updates end." } }
            @else {
                table {
                    thead { tr { th { "update" } th { "which" } th { "grasp" } th { "lift" } th { "per test seed (grasp)" } } }
                    tbody { @for t in &tests { tr {
                        td { (t.step) }
                        td { @if t.last { "last" } @else { "screened" } @if job.best_step == Some(t.step) && !t.last { " · served" } }
                        td { @if let Some(e) = &t.evaluation { (output::grasp(e)) } }
                        td { @if let Some(e) = &t.evaluation { (output::lift(e)) } }
                        td { @for s in &t.seeds { (output::percent(s.grasp_success_rate)) " " } }
                    } } }
                }
            }
            @if let Some(p) = &policy {
                p { "Policy " a href={ "/policies/" (p.id) } { (p.id) } ": "
                    @for c in &p.checkpoints { (c.kind) " @ " (c.step) " (" code { (&c.sha256[..c.sha256.len().min(12)]) } ") " } }
                h2 { "Rollout" }
                (rollout_box(p))
            }
            h2 { "Settings" }
            details { summary { "the resolved TrainConfig" } pre { (config) } }
            h2 { "Events" }
            p.muted { "The newest " (events.len().min(EVENTS_SHOWN)) " of " (events.len()) "." }
            table #events.compact {
                thead { tr { th { "seq" } th { "at" } th { "event" } th { "what" } } }
                tbody { @for e in events.iter().rev().take(EVENTS_SHOWN) { (event_row(e)) } }
            }
        },
    ))
}

/// A video of the policy acting with one of its checkpoints, rendered by ciqld on demand.
fn rollout_box(policy: &pb::Policy) -> Markup {
    html! {
        div.rollout {
            label { "checkpoint " select #rollout-checkpoint { @for c in &policy.checkpoints { option value=(c.kind) { (c.kind) " (update " (c.step) ")" } } } }
            label { " episode seed " input #rollout-seed type="number" min="0" value="0"; }
            label { " actions " input #rollout-horizon type="number" min="1" max="1000" value="200"; }
            button #render data-policy=(policy.id) { "Render a rollout" }
            span #render-status.muted {}
            div { video #rollout controls muted playsinline width="640" {} }
        }
    }
}

pub fn event_row(e: &pb::JobEvent) -> Markup {
    let json = output::event_json(e);
    let kind = json["type"].as_str().unwrap_or("").to_owned();
    html! { tr { td { (e.seq) } td { (e.at) } td { (kind) } td { (describe_event(e)) } } }
}

/// One line on what an event says.
fn describe_event(e: &pb::JobEvent) -> String {
    use pb::job_event::Body;
    match &e.body {
        Some(Body::Started(s)) => format!(
            "attempt {} on {} from update {} ({}, {} threads)",
            s.attempt, s.worker, s.resumed_from_step, s.precision, s.threads
        ),
        Some(Body::Progress(p)) => {
            let l = p.losses.unwrap_or_default();
            format!(
                "update {}: critic {:.3}, actor {:.3}, Q expert {:.1} agent {:.1}, {:.0}/s",
                p.step, l.critic_loss, l.actor_loss, l.q_expert, l.q_agent, p.updates_per_sec
            )
        }
        Some(Body::Screened(s)) => format!(
            "update {}: screened lift {}{}",
            s.step,
            s.evaluation.as_ref().map_or("-".into(), output::lift),
            if s.kept { ", kept" } else { "" }
        ),
        Some(Body::Evaluated(s)) => format!(
            "update {}: grasp {}",
            s.step,
            s.evaluation.as_ref().map_or("-".into(), output::grasp)
        ),
        Some(Body::Tested(t)) => format!(
            "update {}{}: re-tested grasp {}",
            t.step,
            if t.last { " (last)" } else { "" },
            t.evaluation.as_ref().map_or("-".into(), output::grasp)
        ),
        Some(Body::Checkpoint(c)) => format!("{} checkpoint at update {}", c.kind, c.step),
        Some(Body::Finished(f)) => {
            format!("{} {}", output::state_name(f.state), f.message).trim().to_owned()
        }
        Some(Body::Held(h)) => format!("on hold after update {}", h.step),
        Some(Body::Released(_)) => "released".into(),
        Some(Body::StoppedEarly(s)) => output::stopped_early(s),
        Some(Body::Unreadable(u)) => format!("unreadable: {}", u.reason),
        Some(Body::Snapshot(_)) | None => String::new(),
    }
}

// ----- datasets -----

pub async fn datasets(State(ui): State<Ui>, token: Token) -> UiResult<Html<String>> {
    let mut client = pb::datasets_client::DatasetsClient::new(ui.channel());
    let sets = client
        .list(token.request(pb::ListDatasetsRequest::default())?)
        .await?
        .into_inner()
        .datasets;
    Ok(layout(
        "Datasets",
        "datasets",
        html! {
            h1 { "Datasets" }
            table {
                thead { tr { th { "id" } th { "name" } th { "env" } th { "format" } th { "trajectories" } th { "transitions" } th { "length min / mean / max" } th { "labelled" } th { "created" } th { "sha256" } } }
                tbody { @for d in &sets { tr {
                    td { a href={ "/datasets/" (d.id) } { (d.id) } }
                    td { a href={ "/datasets/" (d.id) } { (d.name) } }
                    td { (d.env) } td { (output::format_name(d.format)) }
                    td { (d.trajectories) } td { (d.transitions) }
                    td { (d.min_length) " / " (format!("{:.1}", d.mean_length)) " / " (d.max_length) }
                    td { @if d.labelled { "yes" } @else { "no" } }
                    td { (d.created_at) }
                    td { code { (&d.sha256[..d.sha256.len().min(12)]) } }
                } } }
            }
        },
    ))
}

#[derive(serde::Deserialize, Default)]
pub struct PageQuery {
    pub page: Option<usize>,
}

pub async fn dataset(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
    Query(q): Query<PageQuery>,
) -> UiResult<Html<String>> {
    let mut client = pb::datasets_client::DatasetsClient::new(ui.channel());
    let d = client
        .get(token.request(pb::GetDatasetRequest { id, name: String::new() })?)
        .await?
        .into_inner();
    let score = ui.score(&token, id).await?;
    let s = &score.summary;
    let page = q.page.unwrap_or(0);
    let pages = (d.trajectories as usize).div_ceil(TRAJECTORIES_PER_PAGE).max(1);
    if page >= pages {
        return Err(UiError::BadRequest(format!(
            "page {page}: the dataset has pages 0 to {}",
            pages - 1
        )));
    }
    let first = page * TRAJECTORIES_PER_PAGE;
    let shown: Vec<&pb::TrajectoryWeights> =
        score.weights.iter().skip(first).take(TRAJECTORIES_PER_PAGE).collect();
    let length_hist = output::histogram_json(d.length_histogram.as_ref());
    Ok(layout(
        &d.name,
        "dataset",
        html! {
            h1 { "Dataset " (d.id) " " small { (d.name) } }
            dl.summary {
                dt { "env, format" } dd { (d.env) ", " (output::format_name(d.format)) }
                dt { "trajectories, transitions" } dd { (d.trajectories) ", " (d.transitions) }
                dt { "length min / mean / max" } dd { (d.min_length) " / " (format!("{:.1}", d.mean_length)) " / " (d.max_length) }
                dt { "sha256" } dd { code { (d.sha256) } }
                dt { "confidence" } dd {
                    "mean w " (format!("{:.3}", s.alpha)) ", noise (w = 0) " (output::percent(s.noise_fraction))
                    @if let Some(auc) = s.roc_auc { ", ROC AUC against the labels " (format!("{auc:.3}")) }
                    @if let Some(p) = &s.params { " (θn " (p.theta_n_deg.unwrap_or(60.0)) "°, the default parameters)" }
                }
                @if !d.description.is_empty() { dt { "description" } dd { (d.description) } }
            }
            div.charts.pair {
                div.chart-box { h3 { "Trajectory lengths" } div.histogram data-title="trajectories" data-hist=(length_hist.to_string()) {} }
                div.chart-box { h3 { "Confidence w of every transition" } div.histogram data-title="transitions" data-hist=(output::histogram_json(s.histogram.as_ref()).to_string()) {} }
            }
            h2 { "Trajectories " (first) "–" ((first + shown.len()).saturating_sub(1)) " of " (d.trajectories) }
            p.muted { "Each transition's confidence over time (red: noise, w = 0; green: w = 1; blue: the actuator stage's w > 1), the end effector's path seen from above and from the side coloured by w, and a replay rendered by ciqld on demand." }
            p.pager {
                @if page > 0 { a href={ "/datasets/" (id) "?page=" (page - 1) } { "← previous" } " " }
                "page " (page + 1) " of " (pages)
                @if page + 1 < pages { " " a href={ "/datasets/" (id) "?page=" (page + 1) } { "next →" } }
            }
            div #trajectories data-dataset=(id) data-page=(page) {
                @for t in &shown {
                    div.trajectory data-index=(t.index) {
                        h3 { (t.index) ": " (t.name) " " small.muted { (t.weights.len()) " transitions, mean w " (format!("{:.3}", mean(&t.weights))) } }
                        div.row {
                            div.timeline {}
                            canvas.path width="240" height="240" title="x-y (above)" {}
                            canvas.path.side width="240" height="240" title="x-z (side)" {}
                            div.replay {
                                button.replay-button data-dataset=(id) data-index=(t.index) { "Replay" }
                                video controls muted playsinline width="320" {}
                            }
                        }
                    }
                }
            }
        },
    ))
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 }
}

// ----- sweeps -----

pub async fn sweeps(State(ui): State<Ui>, token: Token) -> UiResult<Html<String>> {
    let mut client = pb::sweeps_client::SweepsClient::new(ui.channel());
    let sweeps = client.list(token.request(pb::ListSweepsRequest {})?).await?.into_inner().sweeps;
    Ok(layout(
        "Sweeps",
        "sweeps",
        html! {
            h1 { "Sweeps" }
            table {
                thead { tr { th { "id" } th { "name" } th { "created" } th { "jobs" } th { "queued" } th { "running" } th { "succeeded" } th { "failed" } th { "cancelled" } th { "held" } th { "left" } } }
                tbody { @for s in sweeps.iter().rev() { tr {
                    td { a href={ "/sweeps/" (s.id) } { (s.id) } }
                    td { a href={ "/sweeps/" (s.id) } { (s.name) } }
                    td { (s.created_at) } td { (s.jobs.len()) }
                    td { (s.queued) } td { (s.running) } td { (s.succeeded) } td { (s.failed) } td { (s.cancelled) } td { (s.held) }
                    td { (output::sweep_left(s)) }
                } } }
            }
        },
    ))
}

fn stat(s: &pb::Stat) -> Markup {
    html! {
        @if s.n == 0 { "-" } @else {
            (format!("{:.1} ± {:.1}", 100.0 * s.mean, 100.0 * s.std))
            @if s.episodes > 0 { br; small.muted { (format!("[{:.0}, {:.0}] of {}, n {}", 100.0 * s.ci95_low, 100.0 * s.ci95_high, s.episodes, s.n)) } }
        }
    }
}

fn table_rows(title: &str, algorithms: &[String], rows: &[pb::TableRow]) -> Markup {
    html! {
        @if !rows.is_empty() {
            h3 { (title) }
            table.report {
                thead { tr { th {} @for a in algorithms { th { (a) } } } }
                tbody { @for r in rows { tr { th { (r.key) } @for c in &r.cells { td { (stat(c)) } } } } }
            }
        }
    }
}

pub async fn sweep(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
) -> UiResult<Html<String>> {
    let mut client = pb::sweeps_client::SweepsClient::new(ui.channel());
    let s = client.get(token.request(pb::GetSweepRequest { id })?).await?.into_inner();
    let report = if s.succeeded > 0 {
        client
            .report(token.request(pb::ReportSweepsRequest { ids: vec![id] })?)
            .await
            .map(|r| r.into_inner())
    } else {
        Err(tonic::Status::failed_precondition("no job of the sweep has succeeded yet"))
    };
    Ok(layout(
        &s.name,
        "sweep",
        html! {
            h1 { "Sweep " (s.id) " " small { (s.name) } }
            p { (s.jobs.len()) " jobs: " (s.queued) " queued, " (s.running) " running, " (s.succeeded) " succeeded, " (s.failed) " failed, " (s.cancelled) " cancelled, " (s.held) " held. " (output::sweep_left(&s)) }
            h2 { "Table I: grasp success (%), mean ± std over seeds, pooled 95% interval" }
            @match &report {
                Ok(r) => {
                    (table_rows("by dataset", &r.algorithms, &r.success_by_dataset))
                    (table_rows("by noise angle θn", &r.algorithms, &r.success_by_theta))
                    p.muted { (r.jobs_counted) " jobs counted, " (r.jobs_left_out) " left out (failed, cancelled or unfinished)." }
                }
                Err(e) => p.muted { "No report yet: " (e.message()) }
            }
            h2 { "Jobs" }
            table {
                thead { tr { th { "job" } th { "algorithm" } th { "dataset" } th { "θn" } th { "seed" } th { "state" } th { "step" } th { "best re-tested" } th { "policy" } } }
                tbody { @for j in &s.jobs { tr {
                    td { a href={ "/jobs/" (j.job_id) } { (j.job_id) } }
                    td { (j.algorithm) } td { (j.dataset_id) } td { (j.theta_n_deg) } td { (j.seed) }
                    td { (output::state_label(j.state, j.held)) }
                    td { (output::steps(j.step, j.updates, j.stopped_early_at)) }
                    td { (output::best(j.best_tested.as_ref(), j.best_step, None)) }
                    td { @if j.policy_id > 0 { a href={ "/policies/" (j.policy_id) } { (j.policy_id) } } }
                } } }
            }
            h2 { "Curves by cell" }
            p.muted { "Per job: screening lift (line) and the re-tests' grasp with 95% intervals (points), as `ciql sweep report --out` draws them." }
            div #sweep-curves.charts.grid data-sweep=(id) {}
        },
    ))
}

// ----- policies -----

pub async fn policies(State(ui): State<Ui>, token: Token) -> UiResult<Html<String>> {
    let mut client = pb::policies_client::PoliciesClient::new(ui.channel());
    let list = client
        .list(token.request(pb::ListPoliciesRequest::default())?)
        .await?
        .into_inner()
        .policies;
    Ok(layout(
        "Policies",
        "policies",
        html! {
            h1 { "Policies" }
            table {
                thead { tr { th { "id" } th { "name" } th { "job" } th { "algorithm" } th { "env" } th { "checkpoints" } th { "created" } } }
                tbody { @for p in list.iter().rev() { tr {
                    td { a href={ "/policies/" (p.id) } { (p.id) } }
                    td { (p.name) }
                    td { @if p.job_id > 0 { a href={ "/jobs/" (p.job_id) } { (p.job_id) } } }
                    td { (p.algorithm) } td { (p.env) }
                    td { @for c in &p.checkpoints { (c.kind) " @ " (c.step) @if let Some(e) = &c.tested { " " (output::grasp(e)) } br; } }
                    td { (p.created_at) }
                } } }
            }
        },
    ))
}

pub async fn policy(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
) -> UiResult<Html<String>> {
    let mut client = pb::policies_client::PoliciesClient::new(ui.channel());
    let p = client.get(token.request(pb::GetPolicyRequest { id })?).await?.into_inner();
    let zeros = vec!["0"; p.observation_size as usize].join(", ");
    Ok(layout(
        &format!("Policy {id}"),
        "policy",
        html! {
            h1 { "Policy " (p.id) " " small { (p.name) } }
            dl.summary {
                dt { "job" } dd { @if p.job_id > 0 { a href={ "/jobs/" (p.job_id) } { (p.job_id) } } @else { "-" } }
                dt { "algorithm, env" } dd { (p.algorithm) ", " (p.env) }
                dt { "observation, action" } dd { (p.observation_size) " numbers in, " (p.action_size) " out" }
                @if let Some(e) = &p.last_evaluation { dt { "the job's last screening" } dd { "grasp " (output::grasp(e)) ", lift " (output::lift(e)) } }
                dt { "created" } dd { (p.created_at) }
            }
            h2 { "Checkpoints" }
            table {
                thead { tr { th { "kind" } th { "update" } th { "re-tested grasp" } th { "lift" } th { "bytes" } th { "sha256" } } }
                tbody { @for c in &p.checkpoints { tr {
                    td { (c.kind) } td { (c.step) }
                    td { @if let Some(e) = &c.tested { (output::grasp(e)) } @else { (c.grasp_success_rate.map_or("-".to_owned(), output::percent)) } }
                    td { @if let Some(e) = &c.tested { (output::lift(e)) } }
                    td { (c.bytes) } td { code { (c.sha256) } }
                } } }
            }
            h2 { "Act" }
            p.muted { "One observation of " (p.observation_size) " numbers (comma or space separated; the env's slices are listed by `ciqld env describe`); ciqld answers the action as Act does." }
            form #act data-policy=(p.id) {
                textarea #act-observation name="observation" rows="4" cols="100" { (zeros) }
                div {
                    label { "checkpoint " select name="checkpoint" { @for c in &p.checkpoints { option value=(c.kind) { (c.kind) " (update " (c.step) ")" } } } }
                    label { " " input type="checkbox" name="sample"; " sample" }
                    " " button #act-submit type="submit" { "Act" }
                }
                pre #act-result {}
            }
            h2 { "Rollout" }
            (rollout_box(&p))
        },
    ))
}

/// For the live stream: raw HTML.
pub fn markup_string(m: Markup) -> String {
    let PreEscaped(s) = m;
    s
}
