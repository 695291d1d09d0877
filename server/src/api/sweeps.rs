//! `ciql.v1.Sweeps`: a grid of jobs from one request, watched, held, cancelled and reported
//! as a whole.
use std::pin::Pin;
use std::sync::Arc;

use ciql_proto::v1::{self as pb, sweeps_server::Sweeps};
use tokio_stream::{Stream, StreamExt as _};
use tonic::{Request, Response, Status};

use super::{Context, convert};
use crate::error::{Error, Result};
use crate::jobs::pace::Pace;
use crate::jobs::{JobState, follow, report, sweep};
use crate::store::{JobRow, SweepRow};

#[derive(Debug)]
pub struct SweepsApi {
    ctx: Arc<Context>,
}

fn sweep_to_pb(s: &SweepRow) -> pb::Sweep {
    let count = |state: JobState| s.jobs.iter().filter(|(_, j)| j.state == state).count() as u32;
    let pace = Pace::of(s.jobs.iter().map(|(_, j)| j));
    pb::Sweep {
        id: s.id,
        name: s.name.clone(),
        created_at: s.created_at.clone(),
        jobs: s
            .jobs
            .iter()
            .map(|(c, j)| {
                let job = convert::job_to_pb(j);
                pb::SweepJob {
                    job_id: j.id,
                    algorithm: c.algorithm.clone(),
                    dataset_id: c.dataset_id,
                    theta_n_deg: c.theta_n_deg,
                    seed: c.seed,
                    state: job.state,
                    step: j.step,
                    updates: j.updates,
                    last_evaluation: job.last_evaluation,
                    policy_id: job.policy_id,
                    best_tested: job.best_tested,
                    best_step: job.best_step,
                    held: j.held,
                    updates_per_sec: job.updates_per_sec,
                    eta_s: job.eta_s,
                    stopped_early_at: job.stopped_early_at,
                }
            })
            .collect(),
        queued: count(JobState::Queued),
        running: count(JobState::Running),
        succeeded: count(JobState::Succeeded),
        failed: count(JobState::Failed),
        cancelled: count(JobState::Cancelled),
        finished: s.jobs.iter().all(|(_, j)| j.state.is_finished()),
        held: s.jobs.iter().filter(|(_, j)| j.held).count() as u32,
        updates_left: pace.updates_left,
        updates_per_sec: pace.updates_per_sec,
        eta_s: pace.eta_s(),
    }
}

fn stat_to_pb(s: &report::Stat) -> pb::Stat {
    let (ci95_low, ci95_high) = s.ci95();
    pb::Stat {
        mean: s.mean,
        std: s.std,
        n: s.n as u32,
        successes: s.successes as u32,
        episodes: s.episodes as u32,
        ci95_low,
        ci95_high,
    }
}

impl SweepsApi {
    pub fn new(ctx: Arc<Context>) -> Self {
        Self { ctx }
    }

    async fn create(&self, r: pb::CreateSweepRequest) -> Result<pb::Sweep> {
        let request = convert::sweep_request(&r)?;
        let jobs =
            sweep::plan(&self.ctx.store, self.ctx.limits.max_job_memory_bytes, &request).await?;
        let max_queued = self.ctx.scheduler.config().max_queued;
        let id = self.ctx.store.insert_sweep(&r.name, &request.spec(), &jobs, max_queued).await?;
        self.ctx.scheduler.wake();
        Ok(sweep_to_pb(&self.ctx.store.sweep(id).await?))
    }

    /// Applies `action` (cancel, hold or release) to every job of sweep `id` that has not
    /// ended and that `wanted` picks. A job the action no longer fits (it ended, or was
    /// cancelled or released, between the read and the action) is left as it is.
    async fn each_job<F, Fut>(
        &self,
        id: i64,
        wanted: impl Fn(&JobRow) -> bool,
        action: F,
    ) -> Result<pb::Sweep>
    where
        F: Fn(i64) -> Fut,
        Fut: Future<Output = Result<JobRow>>,
    {
        let sweep = self.ctx.store.sweep(id).await?;
        for (_, job) in sweep.jobs.iter().filter(|(_, j)| !j.state.is_finished() && wanted(j)) {
            match action(job.id).await {
                Ok(_) | Err(Error::FailedPrecondition(_)) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(sweep_to_pb(&self.ctx.store.sweep(id).await?))
    }

    async fn report(&self, ids: &[i64]) -> Result<pb::SweepReport> {
        crate::bounds::sweeps::REPORT_SWEEPS.check(ids.len())?;
        let mut sweeps: Vec<SweepRow> = Vec::with_capacity(ids.len());
        for (i, &id) in ids.iter().enumerate() {
            if ids[..i].contains(&id) {
                return Err(Error::invalid(
                    format!("ids[{i}]"),
                    format!("sweep {id} is named twice"),
                ));
            }
            sweeps.push(self.ctx.store.sweep(id).await?);
        }
        let jobs: usize = sweeps.iter().map(|s| s.jobs.len()).sum();
        if jobs > sweep::MAX_SWEEP_JOBS {
            return Err(Error::ResourceExhausted(format!(
                "the sweeps have {jobs} jobs; a report pools at most {}",
                sweep::MAX_SWEEP_JOBS
            )));
        }
        report::check_poolable(&sweeps)?;
        let (finished, left_out) =
            report::gather(&self.ctx.store, &self.ctx.policies, &sweeps).await?;
        let r = report::build(&finished, left_out);
        let names: Vec<String> = sweeps.iter().map(|s| format!("{} ({})", s.id, s.name)).collect();
        let title = format!("Sweep{} {}", if names.len() > 1 { "s" } else { "" }, names.join(", "));
        let markdown = report::markdown(&title, &r);
        let row = |key: String, cells: &[report::Stat]| pb::TableRow {
            key,
            cells: cells.iter().map(stat_to_pb).collect(),
        };
        Ok(pb::SweepReport {
            sweep_id: ids[0],
            sweep_ids: ids.to_vec(),
            algorithms: r.algorithms.clone(),
            success_by_dataset: r.by_dataset.iter().map(|(d, c)| row(d.clone(), c)).collect(),
            success_by_theta: r.by_theta.iter().map(|(t, c)| row(format!("{t}"), c)).collect(),
            algorithms_summary: r
                .summaries
                .iter()
                .map(|s| pb::AlgorithmSummary {
                    algorithm: s.algorithm.clone(),
                    pearson_return_length: s.pearson_return_length,
                    completion_steps: Some(stat_to_pb(&s.completion_steps)),
                    table_touches: Some(stat_to_pb(&s.table_touches)),
                    grasp_success: Some(stat_to_pb(&s.grasp_success)),
                    lift_success: Some(stat_to_pb(&s.lift_success)),
                })
                .collect(),
            alignment: finished
                .iter()
                .flat_map(|f| {
                    f.returns.iter().map(|&(length, ret)| pb::AlignmentPoint {
                        algorithm: f.algorithm.clone(),
                        length: length as u32,
                        discounted_return: ret,
                    })
                })
                .collect(),
            markdown,
            jobs_counted: r.counted as u32,
            jobs_left_out: r.left_out as u32,
        })
    }
}

type WatchStream = Pin<Box<dyn Stream<Item = Result<pb::Sweep, Status>> + Send>>;

#[tonic::async_trait]
impl Sweeps for SweepsApi {
    async fn create(
        &self,
        request: Request<pb::CreateSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        Ok(Response::new(self.create(request.into_inner()).await?))
    }

    async fn get(
        &self,
        request: Request<pb::GetSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        Ok(Response::new(sweep_to_pb(&self.ctx.store.sweep(request.into_inner().id).await?)))
    }

    async fn list(
        &self,
        _: Request<pb::ListSweepsRequest>,
    ) -> Result<Response<pb::ListSweepsResponse>, Status> {
        let sweeps = self.ctx.store.sweeps().await?;
        Ok(Response::new(pb::ListSweepsResponse {
            sweeps: sweeps.iter().map(sweep_to_pb).collect(),
        }))
    }

    type WatchStream = WatchStream;

    async fn watch(
        &self,
        request: Request<pb::GetSweepRequest>,
    ) -> Result<Response<WatchStream>, Status> {
        let id = request.into_inner().id;
        let followed =
            follow::follow_sweep(self.ctx.store.clone(), &self.ctx.scheduler, id).await?;
        let stream = tokio_stream::wrappers::ReceiverStream::new(followed)
            .map(|s| s.map(|s| sweep_to_pb(&s)).map_err(Status::from));
        Ok(Response::new(super::until_stopping(stream, &self.ctx.stopping)))
    }

    async fn cancel(
        &self,
        request: Request<pb::GetSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        let scheduler = &self.ctx.scheduler;
        let id = request.into_inner().id;
        Ok(Response::new(self.each_job(id, |_| true, |job| scheduler.cancel(job)).await?))
    }

    async fn hold(
        &self,
        request: Request<pb::GetSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        let scheduler = &self.ctx.scheduler;
        let id = request.into_inner().id;
        Ok(Response::new(self.each_job(id, |j| !j.held, |job| scheduler.hold(job)).await?))
    }

    async fn release(
        &self,
        request: Request<pb::GetSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        let scheduler = &self.ctx.scheduler;
        let id = request.into_inner().id;
        Ok(Response::new(self.each_job(id, |j| j.held, |job| scheduler.release(job)).await?))
    }

    async fn report(
        &self,
        request: Request<pb::ReportSweepsRequest>,
    ) -> Result<Response<pb::SweepReport>, Status> {
        Ok(Response::new(self.report(&request.into_inner().ids).await?))
    }
}
