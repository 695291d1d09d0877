//! What the pages read after loading: live streams (Server-Sent Events) of the jobs table and
//! of one job's events, the JSON the charts are drawn from, and the few actions (cancel,
//! hold, release, act).
use std::collections::{HashMap, VecDeque};
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use ciql_proto::v1 as pb;
use serde_json::{Value, json};
use tokio::sync::{Mutex, mpsc};
use tokio_stream::wrappers::ReceiverStream;

use super::pages::{self, JobsQuery, PageQuery, TRAJECTORIES_PER_PAGE};
use super::{Token, Ui, UiError, UiResult};
use crate::output;

/// How often the jobs table's stream asks ciqld for the listed jobs: an update reaches an
/// open page within this (plus a render) of ciqld storing it.
const JOBS_POLL: Duration = Duration::from_millis(500);

/// Jobs' events a sweep's curves read at once.
const SWEEP_READS: usize = 8;

/// How often a job's live stream reads the job again for its summary while only progress
/// arrives.
const SUMMARY_EVERY: Duration = Duration::from_secs(2);

type EventStream =
    Sse<axum::response::sse::KeepAliveStream<ReceiverStream<Result<Event, Infallible>>>>;

fn sse(rx: mpsc::Receiver<Result<Event, Infallible>>) -> EventStream {
    Sse::new(ReceiverStream::new(rx)).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}

/// The jobs table, live: every `JOBS_POLL` the listed jobs (as the page's filter) are read
/// again and each row that changed (or appeared) is sent rendered, as `{id, html}` in
/// `changed`, with the ids of every listed job in `ids`.
pub async fn jobs(
    State(ui): State<Ui>,
    token: Token,
    Query(q): Query<JobsQuery>,
) -> UiResult<EventStream> {
    let request = q.request()?;
    let (tx, rx) = mpsc::channel(64);
    tokio::spawn(async move {
        let mut client = pb::jobs_client::JobsClient::new(ui.channel());
        let mut shown: HashMap<i64, String> = HashMap::new();
        loop {
            let answer = match token.request(request.clone()) {
                Ok(r) => client.list(r).await,
                Err(s) => Err(s),
            };
            let event = match answer {
                Ok(list) => {
                    let jobs = list.into_inner().jobs;
                    let mut changed = Vec::new();
                    for j in jobs.iter().rev() {
                        let html = pages::markup_string(pages::job_row(j));
                        if shown.get(&j.id) != Some(&html) {
                            shown.insert(j.id, html.clone());
                            changed.push(json!({ "id": j.id, "html": html }));
                        }
                    }
                    // A job that left the list (another state now, or older than the newest
                    // `limit`) leaves the page too: `ids` is the whole list, newest first.
                    let before = shown.len();
                    shown.retain(|id, _| jobs.iter().any(|j| j.id == *id));
                    let dropped = shown.len() != before;
                    (!changed.is_empty() || dropped).then(|| {
                        let ids: Vec<i64> = jobs.iter().map(|j| j.id).collect();
                        let data = json!({ "ids": ids, "changed": changed });
                        Event::default().event("rows").data(data.to_string())
                    })
                }
                Err(s) => Some(Event::default().event("trouble").data(format!(
                    "ciqld: {:?}: {}",
                    s.code(),
                    s.message()
                ))),
            };
            if let Some(event) = event
                && tx.send(Ok(event)).await.is_err()
            {
                return;
            }
            tokio::select! {
                () = tokio::time::sleep(JOBS_POLL) => {}
                () = tx.closed() => return,
            }
        }
    });
    Ok(sse(rx))
}

/// A job as it is now and every event it has stored so far (Watch, read up to the
/// snapshot's newest seq, so a running job's stream is not followed).
pub async fn events_so_far(
    ui: &Ui,
    token: &Token,
    id: i64,
) -> UiResult<(pb::Job, Vec<pb::JobEvent>)> {
    let mut client = pb::jobs_client::JobsClient::new(ui.channel());
    let mut stream =
        client.watch(token.request(pb::WatchJobRequest { id, after_seq: 0 })?).await?.into_inner();
    let job = match stream.message().await?.and_then(|e| e.body) {
        Some(pb::job_event::Body::Snapshot(j)) => j,
        _ => {
            return Err(UiError::Internal(anyhow::anyhow!(
                "ciqld's Watch began without the job's snapshot"
            )));
        }
    };
    let mut events = Vec::new();
    // A job with no event yet (queued, last_seq 0) has nothing to wait for.
    while events.last().map_or(0, |e: &pb::JobEvent| e.seq) < job.last_seq {
        match stream.message().await? {
            Some(e) => events.push(e),
            None => break,
        }
    }
    Ok((job, events))
}

/// What the charts draw: progress (losses), screenings and re-tests.
fn charted(e: &pb::JobEvent) -> bool {
    use pb::job_event::Body;
    matches!(
        e.body,
        Some(Body::Progress(_) | Body::Screened(_) | Body::Evaluated(_) | Body::Tested(_))
    )
}

pub async fn curves(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
) -> UiResult<Json<Value>> {
    let (job, events) = events_so_far(&ui, &token, id).await?;
    let events: Vec<Value> = events.iter().filter(|e| charted(e)).map(output::event_json).collect();
    Ok(Json(json!({ "job": output::job_json(&job), "last_seq": job.last_seq, "events": events })))
}

#[derive(serde::Deserialize, Default)]
pub struct AfterQuery {
    after: Option<i64>,
}

/// One job's events, live: each stored event after `after` (or the browser's Last-Event-ID
/// on a reconnection) as its JSON, with the job's summary rendered again as it changes;
/// `end` once the job has ended.
pub async fn job_events(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
    Query(q): Query<AfterQuery>,
    headers: HeaderMap,
) -> UiResult<EventStream> {
    let resumed =
        headers.get("last-event-id").and_then(|v| v.to_str().ok()).and_then(|v| v.parse().ok());
    let after_seq = resumed.or(q.after).unwrap_or(0);
    let mut client = pb::jobs_client::JobsClient::new(ui.channel());
    let mut stream =
        client.watch(token.request(pb::WatchJobRequest { id, after_seq })?).await?.into_inner();
    let (tx, rx) = mpsc::channel(256);
    tokio::spawn(async move {
        let send = |e: Event| {
            let tx = tx.clone();
            async move { tx.send(Ok(e)).await.is_ok() }
        };
        // The summary is read again for events that change it, and for progress at most
        // every SUMMARY_EVERY (a catching-up stream sends hundreds at once).
        let mut summarised: Option<std::time::Instant> = None;
        loop {
            let message = tokio::select! {
                m = stream.message() => m,
                () = tx.closed() => return,
            };
            match message {
                Ok(Some(e)) => {
                    let due = !matches!(e.body, Some(pb::job_event::Body::Progress(_)))
                        || summarised.is_none_or(|at| at.elapsed() >= SUMMARY_EVERY);
                    let summary = match &e.body {
                        Some(pb::job_event::Body::Snapshot(j)) => Some(j.clone()),
                        _ if due => match token.request(pb::GetJobRequest { id }) {
                            Ok(r) => client.get(r).await.ok().map(|r| r.into_inner()),
                            Err(_) => None,
                        },
                        _ => None,
                    };
                    if summary.is_some() {
                        summarised = Some(std::time::Instant::now());
                    }
                    if e.seq > 0 {
                        let event = Event::default()
                            .event("job")
                            .id(e.seq.to_string())
                            .data(output::event_json(&e).to_string());
                        if !send(event).await {
                            return;
                        }
                    }
                    if let Some(j) = summary {
                        let html = pages::markup_string(pages::job_summary(&j));
                        if !send(Event::default().event("summary").data(html)).await {
                            return;
                        }
                    }
                }
                Ok(None) => {
                    let _ = send(Event::default().event("end").data("")).await;
                    return;
                }
                Err(s) => {
                    let _ = send(Event::default().event("trouble").data(format!(
                        "ciqld: {:?}: {}",
                        s.code(),
                        s.message()
                    )))
                    .await;
                    return;
                }
            }
        }
    });
    Ok(sse(rx))
}

/// Cancel, hold or release, from a button; answers the job's row as it is now.
pub async fn job_action(
    State(ui): State<Ui>,
    token: Token,
    Path((id, action)): Path<(i64, String)>,
) -> UiResult<Json<Value>> {
    let mut client = pb::jobs_client::JobsClient::new(ui.channel());
    let job = match action.as_str() {
        "cancel" => client.cancel(token.request(pb::CancelJobRequest { id })?).await?,
        "hold" => client.hold(token.request(pb::HoldJobRequest { id })?).await?,
        "release" => client.release(token.request(pb::ReleaseJobRequest { id })?).await?,
        other => {
            return Err(UiError::BadRequest(format!(
                "action {other:?}: expected cancel, hold or release"
            )));
        }
    }
    .into_inner();
    Ok(Json(
        json!({ "id": job.id, "state": output::state_name(job.state), "html": pages::markup_string(pages::job_row(&job)) }),
    ))
}

/// A dataset's confidence with the default parameters: scored once per dataset (a dataset
/// never changes) and kept for the last few datasets shown.
pub struct Score {
    pub summary: pb::ScoreSummary,
    pub weights: Vec<pb::TrajectoryWeights>,
}

#[derive(Default)]
pub struct Scores(Mutex<VecDeque<(i64, Arc<Score>)>>);

const SCORES_KEPT: usize = 8;

impl Ui {
    pub async fn score(&self, token: &Token, dataset: i64) -> UiResult<Arc<Score>> {
        if let Some((_, s)) = self.inner.scores.0.lock().await.iter().find(|(id, _)| *id == dataset)
        {
            return Ok(s.clone());
        }
        let mut client = pb::datasets_client::DatasetsClient::new(self.channel());
        let request = pb::ScoreRequest { dataset_id: dataset, params: None, include_weights: true };
        let mut stream = client.score(token.request(request)?).await?.into_inner();
        let (mut summary, mut weights) = (None, Vec::new());
        while let Some(m) = stream.message().await? {
            match m.item {
                Some(pb::score_response::Item::Summary(s)) => summary = Some(s),
                Some(pb::score_response::Item::Weights(w)) => weights.push(w),
                None => {}
            }
        }
        let summary = summary
            .ok_or_else(|| UiError::Internal(anyhow::anyhow!("ciqld's Score sent no summary")))?;
        let score = Arc::new(Score { summary, weights });
        let mut kept = self.inner.scores.0.lock().await;
        kept.push_front((dataset, score.clone()));
        kept.truncate(SCORES_KEPT);
        Ok(score)
    }
}

pub async fn confidence(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
    Query(q): Query<PageQuery>,
) -> UiResult<Json<Value>> {
    let score = ui.score(&token, id).await?;
    let first = q.page.unwrap_or(0).saturating_mul(TRAJECTORIES_PER_PAGE);
    let trajectories: Vec<Value> = score
        .weights
        .iter()
        .skip(first)
        .take(TRAJECTORIES_PER_PAGE)
        .map(|t| json!({ "index": t.index, "name": t.name, "weights": t.weights, "eef": t.eef_positions }))
        .collect();
    Ok(Json(json!({ "alpha": score.summary.alpha, "trajectories": trajectories })))
}

/// Each job of a sweep: its screenings (lift, grasp) and re-tests (grasp with interval).
pub async fn sweep_curves(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
) -> UiResult<Json<Value>> {
    let mut sweeps = pb::sweeps_client::SweepsClient::new(ui.channel());
    let sweep = sweeps.get(token.request(pb::GetSweepRequest { id })?).await?.into_inner();
    // The jobs' events are read SWEEP_READS at a time: a sweep of a hundred jobs is a
    // hundred Watch calls, and ciqld answers them side by side.
    // A finished job's events never change: its curves are kept (the newest CURVES_KEPT).
    let limit = Arc::new(tokio::sync::Semaphore::new(SWEEP_READS));
    let mut reads = tokio::task::JoinSet::new();
    let mut read: Vec<Option<Arc<CellCurves>>> = vec![None; sweep.jobs.len()];
    {
        let kept = ui.inner.curves.0.lock().await;
        for (i, j) in sweep.jobs.iter().enumerate() {
            if let Some(c) = kept.get(&j.job_id) {
                read[i] = Some(c.clone());
                continue;
            }
            let (ui, token, limit, id) = (ui.clone(), token.clone(), limit.clone(), j.job_id);
            reads.spawn(async move {
                let _turn = limit.acquire_owned().await.expect("the semaphore is never closed");
                let (job, events) = events_so_far(&ui, &token, id).await?;
                Ok::<_, UiError>((i, pages::finished(job.state), Arc::new(cell_curves(&events))))
            });
        }
    }
    while let Some(done) = reads.join_next().await {
        let (i, done, curves) = done.map_err(|e| UiError::Internal(anyhow::anyhow!("{e}")))??;
        if done {
            let mut kept = ui.inner.curves.0.lock().await;
            if kept.len() >= CURVES_KEPT {
                kept.clear();
            }
            kept.insert(sweep.jobs[i].job_id, curves.clone());
        }
        read[i] = Some(curves);
    }
    let mut cells = Vec::new();
    for (j, curves) in sweep.jobs.iter().zip(read) {
        let curves = curves.expect("every job read or kept");
        cells.push(json!({
            "job_id": j.job_id,
            "label": format!("{} d{} θ{} s{}", j.algorithm, j.dataset_id, j.theta_n_deg, j.seed),
            "state": output::state_name(j.state),
            "screen": curves.screen,
            "tests": curves.tests,
        }));
    }
    Ok(Json(json!({ "cells": cells })))
}

/// One job's screenings and re-tests, as a sweep's curves draw them.
pub struct CellCurves {
    screen: Vec<Value>,
    tests: Vec<Value>,
}

fn cell_curves(events: &[pb::JobEvent]) -> CellCurves {
    let curves = crate::plot::Curves::from_events("", events);
    let screen = curves
        .screenings
        .iter()
        .map(|(s, e)| json!([s, e.lift_success_rate, e.grasp_success_rate]))
        .collect();
    let tests = curves
        .tests
        .iter()
        .map(|(s, e)| {
            json!([s, e.grasp_success_rate, e.grasp_ci95_low, e.grasp_ci95_high, e.episodes])
        })
        .collect();
    CellCurves { screen, tests }
}

/// Finished jobs' curves, by job id.
#[derive(Default)]
pub struct KeptCurves(Mutex<HashMap<i64, Arc<CellCurves>>>);

/// Finished jobs whose curves are kept; past it the whole map starts again.
const CURVES_KEPT: usize = 10_000;

#[derive(serde::Deserialize)]
pub struct ActForm {
    observation: String,
    #[serde(default)]
    checkpoint: String,
    #[serde(default)]
    sample: bool,
}

/// The act box: one observation as text (numbers separated by commas or spaces).
pub async fn act(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
    Json(form): Json<ActForm>,
) -> UiResult<Json<Value>> {
    let observations = form
        .observation
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .enumerate()
        .map(|(i, s)| {
            s.parse::<f32>().map_err(|_| {
                UiError::BadRequest(format!("observation[{i}]: {s:?} is not a number"))
            })
        })
        .collect::<UiResult<Vec<f32>>>()?;
    let mut client = pb::policies_client::PoliciesClient::new(ui.channel());
    let request = pb::ActRequest {
        policy_id: id,
        checkpoint: form.checkpoint,
        observations,
        sample: form.sample,
    };
    let answer = client.act(token.request(request)?).await?.into_inner();
    Ok(Json(json!({ "actions": answer.actions, "batch": answer.batch })))
}
