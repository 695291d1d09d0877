//! `ciql.v1.Policies`: list, get, act, control sessions, reward recovery, evaluation, videos.
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use ciql_proto::v1::{self as pb, policies_server::Policies};
use tokio_stream::{Stream, StreamExt as _};
use tonic::{Request, Response, Status, Streaming};

use super::Context;
use super::convert;
use super::video::{self, VideoStream};
use crate::error::{Error, Result};
use crate::learn::train;
use crate::serving::off_executor;
use crate::video::record::{self, Rollouts};

use crate::bounds::policies::{ACTION, OBSERVATION};

#[derive(Debug)]
pub struct PoliciesApi {
    ctx: Arc<Context>,
}

/// N observations, N actions and N next observations, each row of its width and bounds.
pub(crate) fn check_transitions(t: &pb::Transitions, o: usize, a: usize) -> Result<()> {
    let n =
        convert::rows("transitions.observations", &t.observations, o, "observation", OBSERVATION)?;
    crate::bounds::policies::REWARD_ROWS.check(n)?;
    for (field, values, width, what, bound) in [
        ("transitions.actions", &t.actions, a, "action", ACTION),
        ("transitions.next_observations", &t.next_observations, o, "observation", OBSERVATION),
    ] {
        let m = convert::rows(field, values, width, what, bound)?;
        if m != n {
            return Err(Error::invalid(field, format!("{m} rows for {n} observations")));
        }
    }
    Ok(())
}

impl PoliciesApi {
    pub fn new(ctx: Arc<Context>) -> Self {
        Self { ctx }
    }

    async fn act(&self, r: pb::ActRequest) -> Result<pb::ActResponse> {
        let loaded = self.ctx.policies.get(r.policy_id, &r.checkpoint).await?;
        let rows = convert::act_rows(&r.observations, loaded.policy.observation_size)?;
        let actions = loaded.act(r.observations, rows, r.sample).await?;
        Ok(pb::ActResponse { actions, batch: rows as u32 })
    }

    async fn recover(&self, r: pb::RecoverRewardRequest) -> Result<pb::RecoverRewardResponse> {
        let found = self.ctx.policies.checkpoint(r.policy_id, &r.checkpoint).await?;
        let cache = &self.ctx.policies;
        match r.input {
            Some(pb::recover_reward_request::Input::Transitions(t)) => {
                check_transitions(&t, found.0.observation_size, found.0.action_size)?;
                let rewards = cache
                    .recover_transitions(found, t.observations, t.actions, t.next_observations)
                    .await?;
                Ok(pb::RecoverRewardResponse { rewards, ..Default::default() })
            }
            Some(pb::recover_reward_request::Input::DatasetId(id)) => {
                let alignment = cache.dataset_alignment(found, id).await?;
                Ok(convert::alignment_to_pb(&alignment))
            }
            None => Err(Error::invalid("input", "send transitions or a dataset_id")),
        }
    }

    /// Runs on a blocking thread; stops (CANCELLED) at the next step once the caller goes
    /// away, its deadline passes, or the server stops.
    async fn evaluate(&self, r: pb::EvaluateRequest) -> Result<pb::EvaluateResponse> {
        use crate::bounds::policies as b;
        let (policy, checkpoint) = self.ctx.policies.checkpoint(r.policy_id, &r.checkpoint).await?;
        let (episodes, horizon, seed) = convert::rollout_numbers(
            (r.episodes, r.horizon, r.seed),
            10,
            b::EVAL_EPISODES,
            b::EVAL_HORIZON,
        )?;
        let compiled = self.ctx.compiled(&policy.env).await?;
        let horizon = horizon.unwrap_or(compiled.spec.horizon);
        let cache = self.ctx.policies.clone();
        let started = Instant::now();
        let (token, _cancel_on_drop) = self.ctx.call_token();
        // At the background priority, as videos: robots' Act and Control calls come first.
        let evaluation = crate::serving::in_background("evaluate", move || {
            let learner = cache.load_learner(&policy, &checkpoint)?;
            // The episodes' environments step on every core (no spin-waiting threads: a
            // training job beside it only shares the cores).
            let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
            train::evaluate_until(
                &learner.policy(),
                &compiled,
                episodes,
                horizon,
                seed,
                threads,
                &|| token.is_cancelled(),
            )
        })
        .await?;
        Ok(pb::EvaluateResponse {
            evaluation: Some(convert::evaluation_to_pb(&evaluation)),
            seconds: started.elapsed().as_secs_f64(),
        })
    }

    async fn render(&self, r: pb::RenderPolicyRequest) -> Result<VideoStream> {
        use crate::bounds::video as b;
        let (policy, checkpoint) = self.ctx.policies.checkpoint(r.policy_id, &r.checkpoint).await?;
        let (episodes, horizon, seed_base) =
            convert::rollout_numbers((r.episodes, r.horizon, r.seed), 1, b::EPISODES, b::HORIZON)?;
        let compiled = self.ctx.compiled(&policy.env).await?;
        let plan = Rollouts {
            episodes,
            horizon: horizon.unwrap_or(compiled.spec.horizon),
            seed_base,
            cameras: video::cameras(r.video.as_ref())?,
        };
        let cache = self.ctx.policies.clone();
        video::stream(
            &self.ctx,
            Box::new(move |stop, each| {
                let learner = cache.load_learner(&policy, &checkpoint)?;
                record::rollouts(&learner.policy(), &compiled, &plan, stop, each)
            }),
        )
    }
}

type ControlStream = Pin<Box<dyn Stream<Item = Result<pb::ControlResponse, Status>> + Send>>;
type ExportStream = Pin<Box<dyn Stream<Item = Result<pb::ExportChunk, Status>> + Send>>;

/// Bytes of a file per ExportChunk.
const EXPORT_CHUNK: usize = 1 << 20;

/// An export request's own checks: the format (default onnx).
pub(crate) fn export_format(format: &str) -> Result<String> {
    let format = if format.is_empty() { "onnx" } else { format };
    if !crate::export::FORMATS.contains(&format) {
        return Err(Error::invalid(
            "format",
            format!(
                "{}: the formats written are {}",
                crate::error::quote(format),
                crate::export::FORMATS.join(", ")
            ),
        ));
    }
    Ok(format.to_owned())
}

impl PoliciesApi {
    /// Exports into a temporary folder of the data folder, reads every file into chunks (a
    /// few MB), removes the folder, and streams the chunks.
    async fn export(&self, r: pb::ExportPolicyRequest) -> Result<ExportStream> {
        let format = export_format(&r.format)?;
        let (policy, checkpoint) = self.ctx.policies.checkpoint(r.policy_id, &r.checkpoint).await?;
        let mut provenance = crate::export::Provenance {
            policy_id: Some(policy.id),
            job_id: policy.job_id,
            checkpoint: Some(checkpoint.kind.clone()),
            dataset_sha256: Vec::new(),
        };
        if let Some(job) = policy.job_id {
            for id in self.ctx.store.job(job).await?.dataset_ids {
                provenance.dataset_sha256.push(self.ctx.store.dataset(id).await?.content_sha256);
            }
        }
        let options = crate::export::Options { format, reward: r.reward, provenance };
        let (cache, tmp) = (self.ctx.policies.clone(), self.ctx.data_dir.join("tmp"));
        let chunks = off_executor(move || {
            std::fs::create_dir_all(&tmp).map_err(|e| Error::io("creating the tmp folder", e))?;
            let scratch = tempfile::Builder::new()
                .prefix("export-")
                .tempdir_in(&tmp)
                .map_err(|e| Error::io("creating an export folder", e))?;
            let out = scratch.path().join("policy");
            crate::export::export(&cache.checked_out(&policy, &checkpoint)?, &out, &options)?;
            let mut names: Vec<String> = std::fs::read_dir(&out)
                .map_err(|e| Error::io("reading the export", e))?
                .filter_map(|e| e.ok().and_then(|e| e.file_name().into_string().ok()))
                .collect();
            names.sort();
            let mut chunks = Vec::new();
            for name in names {
                let data = std::fs::read(out.join(&name))
                    .map_err(|e| Error::io("reading the export", e))?;
                let sha256 = hex::encode(<sha2::Sha256 as sha2::Digest>::digest(&data));
                let pieces: Vec<&[u8]> =
                    if data.is_empty() { vec![&[]] } else { data.chunks(EXPORT_CHUNK).collect() };
                let count = pieces.len();
                for (i, piece) in pieces.into_iter().enumerate() {
                    let last = i + 1 == count;
                    chunks.push(pb::ExportChunk {
                        name: name.clone(),
                        data: piece.to_vec(),
                        last,
                        bytes: if last { data.len() as u64 } else { 0 },
                        sha256: if last { sha256.clone() } else { String::new() },
                    });
                }
            }
            Ok(chunks)
        })
        .await?;
        Ok(Box::pin(tokio_stream::iter(chunks.into_iter().map(Ok))))
    }
}

#[tonic::async_trait]
impl Policies for PoliciesApi {
    async fn list(
        &self,
        request: Request<pb::ListPoliciesRequest>,
    ) -> Result<Response<pb::ListPoliciesResponse>, Status> {
        let r = request.into_inner();
        let policies = self
            .ctx
            .store
            .policies(
                (r.job_id != 0).then_some(r.job_id),
                (!r.env.is_empty()).then_some(r.env.as_str()),
                None,
            )
            .await?;
        Ok(Response::new(pb::ListPoliciesResponse {
            policies: policies.iter().map(convert::policy_to_pb).collect(),
        }))
    }

    async fn get(
        &self,
        request: Request<pb::GetPolicyRequest>,
    ) -> Result<Response<pb::Policy>, Status> {
        Ok(Response::new(convert::policy_to_pb(
            &self.ctx.store.policy(request.into_inner().id).await?,
        )))
    }

    async fn act(
        &self,
        request: Request<pb::ActRequest>,
    ) -> Result<Response<pb::ActResponse>, Status> {
        Ok(Response::new(self.act(request.into_inner()).await?))
    }

    type ControlStream = ControlStream;

    async fn control(
        &self,
        request: Request<Streaming<pb::ControlRequest>>,
    ) -> Result<Response<ControlStream>, Status> {
        let mut inbound = request.into_inner();
        let open = match inbound.message().await.map_err(super::status::inbound)? {
            Some(pb::ControlRequest { item: Some(pb::control_request::Item::Open(open)) }) => open,
            _ => {
                return Err(Error::invalid(
                    "open",
                    "the first message must open the session (policy_id, checkpoint)",
                )
                .into());
            }
        };
        crate::bounds::policies::CONTROL_RATE.check(open.rate_hz)?;
        // The period an answer must come within to be on time (none without a rate).
        let period =
            (open.rate_hz > 0.0).then(|| std::time::Duration::from_secs_f64(1.0 / open.rate_hz));
        let loaded = self.ctx.policies.get(open.policy_id, &open.checkpoint).await?;
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        let stopping = self.ctx.stopping.clone();
        let (ticks, late) = (
            metrics::counter!(crate::telemetry::CONTROL_TICKS),
            metrics::counter!(crate::telemetry::CONTROL_TICKS_LATE),
        );
        let counted = crate::telemetry::sampler::ControlStream::opened();
        tokio::spawn(async move {
            // Counted open until the session ends, however it ends.
            let _counted = counted;
            // Once the server stops, the session ends (the response stream says UNAVAILABLE)
            // and the request stream is dropped here, so that the connection can close.
            while let Some(message) = tokio::select! {
                message = inbound.next() => message,
                () = stopping.cancelled() => None,
            } {
                let reply = async {
                    match message.map_err(super::status::inbound)?.item {
                        Some(pb::control_request::Item::Observation(o)) => {
                            let arrived = Instant::now();
                            convert::control_observation(&o, loaded.policy.observation_size)?;
                            let action = loaded.act(o.values, 1, open.sample).await?;
                            ticks.increment(1);
                            if period.is_some_and(|p| arrived.elapsed() > p) {
                                late.increment(1);
                            }
                            Ok(pb::ControlResponse { tick: o.tick, action })
                        }
                        _ => Err(Status::from(Error::invalid(
                            "observation",
                            "after the open message, send observations",
                        ))),
                    }
                };
                let reply: Result<pb::ControlResponse, Status> = reply.await;
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    return;
                }
            }
        });
        Ok(Response::new(super::until_stopping(
            tokio_stream::wrappers::ReceiverStream::new(rx),
            &self.ctx.stopping,
        )))
    }

    async fn recover_reward(
        &self,
        request: Request<pb::RecoverRewardRequest>,
    ) -> Result<Response<pb::RecoverRewardResponse>, Status> {
        Ok(Response::new(self.recover(request.into_inner()).await?))
    }

    async fn evaluate(
        &self,
        request: Request<pb::EvaluateRequest>,
    ) -> Result<Response<pb::EvaluateResponse>, Status> {
        Ok(Response::new(self.evaluate(request.into_inner()).await?))
    }

    type RenderStream = VideoStream;

    async fn render(
        &self,
        request: Request<pb::RenderPolicyRequest>,
    ) -> Result<Response<VideoStream>, Status> {
        Ok(Response::new(self.render(request.into_inner()).await?))
    }

    type ExportStream = ExportStream;

    async fn export(
        &self,
        request: Request<pb::ExportPolicyRequest>,
    ) -> Result<Response<ExportStream>, Status> {
        Ok(Response::new(self.export(request.into_inner()).await?))
    }
}
