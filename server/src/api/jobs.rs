//! `ciql.v1.Jobs`: create, get, list, watch, cancel.
use std::pin::Pin;
use std::sync::Arc;

use ciql_proto::v1::{self as pb, jobs_server::Jobs};
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use super::Context;
use super::convert;
use crate::error::{Error, Result};
use crate::jobs::Event;
use crate::learn::objectives::Algorithm;
use crate::learn::parse_device;
use crate::sim::registry;
use crate::store::{EventRow, JobFilter, NewJob};

/// Events read from the store per round while catching up.
const WATCH_PAGE: u32 = 500;

#[derive(Debug)]
pub struct JobsApi {
    ctx: Arc<Context>,
}

impl JobsApi {
    pub fn new(ctx: Arc<Context>) -> Self {
        Self { ctx }
    }

    async fn create(&self, r: pb::CreateJobRequest) -> Result<pb::CreateJobResponse> {
        let jobs = prepare(&self.ctx, &r).await?;
        let ids = self.ctx.store.insert_jobs(&jobs, self.ctx.scheduler.config().max_queued).await?;
        self.ctx.scheduler.wake();
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            out.push(convert::job_to_pb(&self.ctx.store.job(id).await?));
        }
        Ok(pb::CreateJobResponse { jobs: out })
    }
}

/// Checks a job request against the store and expands it into one job per seed.
pub(super) async fn prepare(ctx: &Context, r: &pb::CreateJobRequest) -> Result<Vec<NewJob>> {
    let algorithm = Algorithm::parse(&r.algorithm)?;
    if !r.name.is_empty() {
        convert::name("name", &r.name)?;
    }
    if r.dataset_ids.is_empty() {
        return Err(Error::invalid("dataset_ids", "name at least one dataset to learn from"));
    }
    let mut datasets = Vec::new();
    for &id in &r.dataset_ids {
        datasets.push(ctx.store.dataset(id).await?);
    }
    let env = if r.env.is_empty() { datasets[0].env.clone() } else { registry::spec(&r.env)?.id };
    if let Some(d) = datasets.iter().find(|d| d.env != env) {
        return Err(Error::FailedPrecondition(format!(
            "dataset and env disagree: dataset {} was recorded in {}, the job trains in {env}",
            d.id, d.env
        )));
    }
    let device = if r.device.is_empty() { "cpu".to_owned() } else { r.device.clone() };
    parse_device(&device)?;
    let confidence = convert::confidence_from_pb(r.confidence.as_ref(), "confidence")?;
    let settings = r.settings.clone().unwrap_or_default();
    let seeds = if r.seeds.is_empty() { vec![0] } else { r.seeds.clone() };
    crate::bounds::train::SEEDS.check(seeds.len())?;
    let expert_transitions: usize = datasets.iter().map(|d| d.lengths.iter().sum::<usize>()).sum();
    let mut jobs = Vec::with_capacity(seeds.len());
    for &seed in &seeds {
        let (config, report_every) = convert::train_config(algorithm, &settings, confidence, seed)?;
        let (spec, limit) = (registry::spec(&env)?, ctx.limits.max_job_memory_bytes);
        let need = config.estimated_memory_bytes(
            spec.observation_size,
            spec.action_size,
            expert_transitions,
        );
        if need > limit {
            return Err(Error::ResourceExhausted(format!(
                "settings: the job would need about {} MiB (agent_buffer {}, batch {}, hidden {:?}, {expert_transitions} demonstration transitions), over the server's limit of {} MiB per job (--max-job-memory)",
                need >> 20,
                config.agent_buffer,
                config.learner.batch,
                config.learner.hidden,
                limit >> 20
            )));
        }
        let name = if r.name.is_empty() { algorithm.name().to_owned() } else { r.name.clone() };
        jobs.push(NewJob {
            name: if seeds.len() > 1 { format!("{name}-s{seed}") } else { name },
            algorithm: algorithm.name().to_owned(),
            env: env.clone(),
            seed,
            device: device.clone(),
            updates: config.updates as u64,
            config,
            report_every,
            dataset_ids: r.dataset_ids.clone(),
        });
    }
    Ok(jobs)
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
        let r = request.into_inner();
        let states = r
            .states
            .iter()
            .enumerate()
            .map(|(i, &s)| convert::state_from_pb(&format!("states[{i}]"), s))
            .collect::<Result<Vec<_>>>()?;
        if !r.algorithm.is_empty() {
            Algorithm::parse(&r.algorithm)?;
        }
        let filter = JobFilter {
            states,
            algorithm: (!r.algorithm.is_empty()).then_some(r.algorithm),
            dataset_id: (r.dataset_id != 0).then_some(r.dataset_id),
            limit: r.limit,
        };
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
        let store = self.ctx.store.clone();
        // Subscribed before the job and its past events are read: an event stored after
        // the reads arrives live, one stored before is in the reads.
        let mut live = self.ctx.scheduler.subscribe_job(r.id);
        let job = store.job(r.id).await?;
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        tokio::spawn(async move {
            let snapshot = pb::JobEvent {
                job_id: job.id,
                seq: 0,
                at: String::new(),
                body: Some(pb::job_event::Body::Snapshot(convert::job_to_pb(&job))),
            };
            if tx.send(Ok(snapshot)).await.is_err() {
                return;
            }
            // Sends `row` unless seen; whether the stream is over (the job's last event
            // went, or the caller left).
            let send = async |row: &EventRow, last: &mut i64| -> bool {
                if row.seq <= *last {
                    return false;
                }
                *last = row.seq;
                let finished = matches!(row.body, Event::Finished { .. });
                tx.send(convert::event_to_pb(row).map_err(Status::from)).await.is_err() || finished
            };
            let mut last = r.after_seq;
            let mut catch_up = true;
            loop {
                // From the store: at the start, and after falling behind the live channel.
                while catch_up {
                    let page = match store.job_events(r.id, last, WATCH_PAGE).await {
                        Ok(page) => page,
                        Err(e) => return drop(tx.send(Err(e.into())).await),
                    };
                    for row in &page {
                        if send(row, &mut last).await {
                            return;
                        }
                    }
                    catch_up = page.len() as u32 == WATCH_PAGE;
                }
                // A job that ended at or before `after_seq` has nothing more to say.
                if job.state.is_finished() && job.last_seq <= last {
                    return;
                }
                tokio::select! {
                    received = live.recv() => match received {
                        // A gap means events this watcher has not seen: read them.
                        Ok(row) if row.seq > last + 1 => catch_up = true,
                        Ok(row) => {
                            if send(&row, &mut last).await {
                                return;
                            }
                        }
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => catch_up = true,
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                    },
                    () = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn cancel(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        Ok(Response::new(convert::job_to_pb(
            &self.ctx.scheduler.cancel(request.into_inner().id).await?,
        )))
    }
}
