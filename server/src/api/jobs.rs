//! `ciql.v1.Jobs`: create, get, list, watch, cancel, hold, release.
use std::pin::Pin;
use std::sync::Arc;

use ciql_proto::v1::{self as pb, jobs_server::Jobs};
use tokio_stream::{Stream, StreamExt as _};
use tonic::{Request, Response, Status};

use super::Context;
use super::convert;
use crate::error::{Error, Result};
use crate::jobs::follow::{self, Followed};
use crate::jobs::plan;

#[derive(Debug)]
pub struct JobsApi {
    ctx: Arc<Context>,
}

impl JobsApi {
    pub fn new(ctx: Arc<Context>) -> Self {
        Self { ctx }
    }

    async fn create(&self, r: pb::CreateJobRequest) -> Result<pb::CreateJobResponse> {
        let limit = self.ctx.limits.max_job_memory_bytes;
        let jobs = plan::plan(&self.ctx.store, limit, &convert::job_request(&r)?).await?;
        let ids = self.ctx.store.insert_jobs(&jobs, self.ctx.scheduler.config().max_queued).await?;
        self.ctx.scheduler.wake();
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            out.push(convert::job_to_pb(&self.ctx.store.job(id).await?));
        }
        Ok(pb::CreateJobResponse { jobs: out })
    }
}

type WatchStream = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send>>;

#[tonic::async_trait]
impl Jobs for JobsApi {
    async fn create(
        &self,
        request: Request<pb::CreateJobRequest>,
    ) -> Result<Response<pb::CreateJobResponse>, Status> {
        Ok(Response::new(self.create(request.into_inner()).await?))
    }

    async fn get(&self, request: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        Ok(Response::new(convert::job_to_pb(&self.ctx.store.job(request.into_inner().id).await?)))
    }

    async fn list(
        &self,
        request: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        let filter = convert::job_filter(&request.into_inner())?;
        let jobs = self.ctx.store.jobs(&filter).await?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: jobs.iter().map(convert::job_to_pb).collect(),
        }))
    }

    type WatchStream = WatchStream;

    async fn watch(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<WatchStream>, Status> {
        let r = request.into_inner();
        if r.after_seq < 0 {
            return Err(Error::invalid("after_seq", "must not be negative").into());
        }
        let followed =
            follow::follow(self.ctx.store.clone(), &self.ctx.scheduler, r.id, r.after_seq).await?;
        let events = tokio_stream::wrappers::ReceiverStream::new(followed).map(|item| {
            Ok(match item? {
                Followed::Job(job) => pb::JobEvent {
                    job_id: job.id,
                    seq: 0,
                    at: String::new(),
                    body: Some(pb::job_event::Body::Snapshot(convert::job_to_pb(&job))),
                },
                Followed::Event(row) => convert::event_to_pb(&row)?,
            })
        });
        Ok(Response::new(super::until_stopping(events, &self.ctx.stopping)))
    }

    async fn cancel(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        Ok(Response::new(convert::job_to_pb(
            &self.ctx.scheduler.cancel(request.into_inner().id).await?,
        )))
    }

    async fn hold(
        &self,
        request: Request<pb::HoldJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        Ok(Response::new(convert::job_to_pb(
            &self.ctx.scheduler.hold(request.into_inner().id).await?,
        )))
    }

    async fn release(
        &self,
        request: Request<pb::ReleaseJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        Ok(Response::new(convert::job_to_pb(
            &self.ctx.scheduler.release(request.into_inner().id).await?,
        )))
    }
}
