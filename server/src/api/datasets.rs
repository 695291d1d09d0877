//! `ciql.v1.Datasets`: upload, list, get, delete, score, combine, generate, replay videos.
use std::pin::Pin;
use std::sync::Arc;

use ciql_proto::v1::{self as pb, datasets_server::Datasets, upload_request::Item};
use prost::Message as _;
use tokio::io::AsyncWriteExt as _;
use tokio_stream::{Stream, StreamExt as _};
use tonic::{Request, Response, Status, Streaming};

use super::Context;
use super::convert;
use super::video::{self, VideoStream};
use crate::demos::{Trajectory, combine, dataset, robosuite_hdf5};
use crate::error::{Error, Result};
use crate::jobs::scoring;
use crate::learn::confidence;
use crate::sim::registry;
use crate::store::{Format, NewDataset};
use crate::video::record::{self, Replay};

#[derive(Debug)]
pub struct DatasetsApi {
    ctx: Arc<Context>,
}

impl DatasetsApi {
    pub fn new(ctx: Arc<Context>) -> Self {
        Self { ctx }
    }

    /// Takes `bytes` more of the in-flight upload budget for this call (merged into
    /// `held`), or answers RESOURCE_EXHAUSTED when other uploads hold it.
    fn reserve(
        &self,
        held: &mut Option<tokio::sync::OwnedSemaphorePermit>,
        bytes: u64,
    ) -> Result<()> {
        let over = || {
            Error::ResourceExhausted(format!(
                "uploads in progress hold the server's upload budget of {} bytes (--max-inflight-upload-bytes); retry when they finish",
                self.ctx.limits.max_inflight_upload_bytes
            ))
        };
        let n = u32::try_from(bytes).map_err(|_| over())?;
        let permit =
            self.ctx.upload_budget.clone().try_acquire_many_owned(n).map_err(|_| over())?;
        match held {
            Some(h) => h.merge(permit),
            None => *held = Some(permit),
        }
        Ok(())
    }

    /// Spools HDF5 chunks to a temporary file in the data folder (removed however the call
    /// ends), then parses it off the executor, checking every array's declared shape
    /// before reading it. The parse stops when the call is dropped or the server stops.
    async fn receive_hdf5(
        &self,
        stream: &mut Streaming<pb::UploadRequest>,
        spec: &registry::EnvSpec,
        held: &mut Option<tokio::sync::OwnedSemaphorePermit>,
    ) -> Result<robosuite_hdf5::RecordedFile> {
        let tmp = self.ctx.data_dir.join("tmp");
        tokio::fs::create_dir_all(&tmp)
            .await
            .map_err(|e| Error::io("creating the upload spool folder", e))?;
        let spool = tempfile::Builder::new()
            .prefix("upload-")
            .suffix(".hdf5")
            .tempfile_in(&tmp)
            .map_err(|e| Error::io("creating an upload spool", e))?;
        let mut file = tokio::fs::File::from_std(
            spool.reopen().map_err(|e| Error::io("opening an upload spool", e))?,
        );
        let mut total = 0u64;
        while let Some(message) = self.next(stream).await? {
            match message.item {
                Some(Item::Chunk(bytes)) => {
                    total += bytes.len() as u64;
                    if total > self.ctx.limits.max_upload_bytes {
                        return Err(Error::ResourceExhausted(format!(
                            "upload over the limit of {} bytes",
                            self.ctx.limits.max_upload_bytes
                        )));
                    }
                    self.reserve(held, bytes.len() as u64)?;
                    file.write_all(&bytes)
                        .await
                        .map_err(|e| Error::io("writing an upload spool", e))?;
                }
                Some(Item::Header(_)) => {
                    return Err(Error::invalid("header", "a second header; send it once, first"));
                }
                Some(Item::Trajectory(_)) => {
                    return Err(Error::invalid(
                        "trajectory",
                        "format HDF5 takes file chunks, not trajectories",
                    ));
                }
                None => return Err(Error::invalid("item", "an empty message")),
            }
        }
        if total == 0 {
            return Err(Error::invalid("chunk", "no file bytes were sent"));
        }
        file.flush().await.map_err(|e| Error::io("writing an upload spool", e))?;
        drop(file);
        let (spec, limits) = (spec.clone(), self.ctx.limits.dataset);
        let (token, _cancel_on_drop) = self.ctx.call_token();
        tokio::task::spawn_blocking(move || {
            let path = spool.path().to_owned();
            let stop = || token.is_cancelled();
            // The file's problems are the chunks' problems, as the caller sent them.
            crate::demos::read_hdf5(&path, &spec, &limits, &stop).map_err(|e| match e {
                Error::InvalidArgument { reason, .. } => Error::invalid("chunk", reason),
                other => other,
            })
        })
        .await
        .map_err(|e| Error::Internal(e.into()))?
    }

    /// Converts each trajectory as it arrives. The budget holds what the call keeps: a
    /// converted trajectory (states and next states, float64) is about twice its message.
    async fn receive_trajectories(
        &self,
        stream: &mut Streaming<pb::UploadRequest>,
        spec: &registry::EnvSpec,
        held: &mut Option<tokio::sync::OwnedSemaphorePermit>,
    ) -> Result<Vec<Trajectory>> {
        let limits = self.ctx.limits.dataset;
        let mut demos = Vec::new();
        let (mut total, mut transitions) = (0u64, 0usize);
        while let Some(message) = self.next(stream).await? {
            match message.item {
                Some(Item::Trajectory(t)) => {
                    let size = t.encoded_len() as u64;
                    total += size;
                    if total > self.ctx.limits.max_upload_bytes {
                        return Err(Error::ResourceExhausted(format!(
                            "upload over the limit of {} bytes",
                            self.ctx.limits.max_upload_bytes
                        )));
                    }
                    self.reserve(held, 2 * size)?;
                    let structured = convert::structured(t);
                    let demo = dataset::from_structured(demos.len(), structured, spec, &limits)?;
                    transitions += demo.len();
                    limits.check_size(demos.len() + 1, transitions)?;
                    demos.push(demo);
                }
                Some(Item::Header(_)) => {
                    return Err(Error::invalid("header", "a second header; send it once, first"));
                }
                Some(Item::Chunk(_)) => {
                    return Err(Error::invalid(
                        "chunk",
                        "format TRAJECTORIES takes trajectories, not file chunks",
                    ));
                }
                None => return Err(Error::invalid("item", "an empty message")),
            }
        }
        if demos.is_empty() {
            return Err(Error::invalid("trajectories", "no trajectories were sent"));
        }
        Ok(demos)
    }

    /// The upload's next message; UNAVAILABLE once the server begins to stop (nothing of
    /// the upload is stored, its spool is removed).
    async fn next(
        &self,
        stream: &mut Streaming<pb::UploadRequest>,
    ) -> Result<Option<pb::UploadRequest>> {
        tokio::select! {
            message = stream.message() => message.map_err(broken),
            () = self.ctx.stopping.cancelled() => Err(Error::Stopping),
        }
    }

    async fn upload(&self, mut stream: Streaming<pb::UploadRequest>) -> Result<pb::UploadResponse> {
        let header = match self.next(&mut stream).await? {
            Some(pb::UploadRequest { item: Some(Item::Header(h)) }) => h,
            _ => return Err(Error::invalid("header", "the first message must be the header")),
        };
        let spec = convert::upload_header(&header)?;
        // The call's share of the upload budget, given back when the call ends.
        let mut held = None;
        let (format, demos, source) = match pb::DatasetFormat::try_from(header.format) {
            Ok(pb::DatasetFormat::Hdf5) => {
                let file = self.receive_hdf5(&mut stream, &spec, &mut held).await?;
                dataset::check_recorded(&file.demos, &spec, &self.ctx.limits.dataset)?;
                (
                    Format::Hdf5,
                    file.demos,
                    serde_json::json!({ "file_env": file.env, "env_args": file.env_args }),
                )
            }
            Ok(pb::DatasetFormat::Trajectories) => (
                Format::Trajectories,
                self.receive_trajectories(&mut stream, &spec, &mut held).await?,
                serde_json::json!({}),
            ),
            _ => {
                return Err(Error::invalid(
                    "header.format",
                    format!("{} is not HDF5 or TRAJECTORIES", header.format),
                ));
            }
        };
        let new = NewDataset {
            name: header.name,
            env: spec.id.clone(),
            format,
            description: header.description,
            source,
            observation_size: spec.observation_size,
            action_size: spec.action_size,
            demos,
        };
        let (info, existing) = self.ctx.store.insert_dataset(new).await?;
        drop(held);
        crate::learn::memory::return_freed();
        Ok(pb::UploadResponse { dataset: Some(convert::dataset_to_pb(&info)), existing })
    }

    async fn combine(&self, r: pb::CombineRequest) -> Result<pb::Dataset> {
        convert::combine_request(&r)?;
        let mut parts = Vec::new();
        for &id in &r.dataset_ids {
            parts.push(self.ctx.store.dataset(id).await?);
        }
        let env = parts[0].env.clone();
        if let Some(other) = parts.iter().find(|p| p.env != env) {
            return Err(Error::FailedPrecondition(format!(
                "dataset and env disagree: dataset {} is {}, dataset {} is {}",
                parts[0].id, env, other.id, other.env
            )));
        }
        let drawn: Vec<combine::Part<'_>> =
            parts.iter().map(|p| combine::Part { dataset_id: p.id, lengths: &p.lengths }).collect();
        let (picks, transitions) = combine::picks(&drawn, r.total, r.seed)?;
        self.ctx
            .limits
            .dataset
            .check_size(picks.iter().map(|(_, p)| p.len()).sum(), transitions)?;
        let (info, _) =
            self.ctx.store.insert_combination(&r.name, &env, &r.description, &picks).await?;
        Ok(convert::dataset_to_pb(&info))
    }

    async fn generate(&self, r: pb::GenerateRequest) -> Result<pb::Dataset> {
        use crate::demos::scripted;
        let (quality, count, seed) = convert::generate_request(&r)?;
        let spec = registry::spec("iiwa-lift-v1")?;
        let assets = self.ctx.assets.clone();
        let (token, _cancel_on_drop) = self.ctx.call_token();
        let (demos, drawn) = tokio::task::spawn_blocking(move || {
            let compiled = registry::CompiledEnv::build("iiwa-lift-v1", seed, &assets)?;
            scripted::generate_set_until(&compiled, quality, count, seed, &|| token.is_cancelled())
        })
        .await
        .map_err(|e| Error::Internal(e.into()))??;
        let new = NewDataset {
            name: r.name,
            env: spec.id.clone(),
            format: Format::Generated,
            description: r.description,
            source: serde_json::json!({ "generator": "ciql scripted demonstrator", "quality": quality, "seed": seed, "episodes_drawn": drawn }),
            observation_size: spec.observation_size,
            action_size: spec.action_size,
            demos: demos.into_iter().map(|d| d.obs).collect(),
        };
        let (info, _) = self.ctx.store.insert_dataset(new).await?;
        Ok(convert::dataset_to_pb(&info))
    }

    /// The summary first, then (on request) one message per trajectory. The dataset is read
    /// a page of trajectories at a time, twice (scoring, then the messages): the call holds
    /// one page and the weights (8 bytes a transition), and at most a few messages wait for
    /// the caller at a time. It stops when the caller goes away.
    async fn score(&self, r: pb::ScoreRequest) -> Result<ScoreStream> {
        let params = convert::confidence_from_pb(r.params.as_ref(), "params")?;
        let (token, cancel_on_drop) = self.ctx.call_token();
        let scored = scoring::score(&self.ctx.store, r.dataset_id, params, &token).await?;
        let summary = pb::ScoreResponse {
            item: Some(pb::score_response::Item::Summary(convert::score_summary_to_pb(
                scored.run_id,
                &scored.summary,
                &params,
            ))),
        };
        let head = tokio_stream::once(Ok(summary));
        if !r.include_weights {
            return Ok(super::until_stopping(head, &self.ctx.stopping));
        }
        let trajectories = scored.trajectories(self.ctx.store.clone());
        let items = tokio_stream::wrappers::ReceiverStream::new(trajectories).map(move |t| {
            // Held by the stream: the call's token lives while it streams.
            let _held = &cancel_on_drop;
            let t = t?;
            Ok(pb::ScoreResponse {
                item: Some(pb::score_response::Item::Weights(pb::TrajectoryWeights {
                    index: t.index as u32,
                    name: t.name,
                    weights: t.weights,
                    eef_positions: t.eef_positions,
                })),
            })
        });
        Ok(super::until_stopping(head.chain(items), &self.ctx.stopping))
    }
}

impl DatasetsApi {
    async fn render(&self, r: pb::RenderDatasetRequest) -> Result<VideoStream> {
        let info = self.ctx.store.dataset(r.dataset_id).await?;
        let positions = video::positions(&r.trajectories, info.lengths.len())?;
        let params = convert::confidence_from_pb(r.params.as_ref(), "params")?;
        let cameras = video::cameras(r.video.as_ref())?;
        let compiled = self.ctx.compiled(&info.env).await?;
        let mut trajectories = Vec::with_capacity(positions.len());
        for &p in &positions {
            trajectories.extend(self.ctx.store.dataset_demos_page(r.dataset_id, p, 1).await?);
        }
        let assets = self.ctx.assets.clone();
        video::stream(
            &self.ctx,
            Box::new(move |stop, each| {
                let weights = confidence::score_demos(&trajectories, &compiled.spec, &params)?;
                let replays: Vec<Replay<'_>> = positions
                    .iter()
                    .zip(&trajectories)
                    .zip(weights)
                    .map(|((&position, trajectory), w)| Replay {
                        position,
                        trajectory,
                        confidence: w.iter().map(|&x| x as f32).collect(),
                    })
                    .collect();
                record::replays(&replays, &compiled, &cameras, &assets, stop, each)
            }),
        )
    }
}

/// Why an upload was refused, for the metrics: the in-flight budget was held by others, the
/// upload or one message was over its limit, or what was sent is not a valid dataset. None
/// for failures that are not the caller's (storage, the server stopping).
fn refusal_reason(e: &Error) -> Option<&'static str> {
    match e {
        Error::ResourceExhausted(m) if m.contains("--max-inflight-upload-bytes") => Some("budget"),
        Error::ResourceExhausted(_) => Some("too_large"),
        Error::InvalidArgument { .. } | Error::FailedPrecondition(_) => Some("invalid"),
        _ => None,
    }
}

/// A stream that broke before its end (the caller went away or sent garbage).
/// What a broken upload stream means: a message over the size limit (RESOURCE_EXHAUSTED)
/// or that does not decode (INVALID_ARGUMENT, naming `stream`) as every call reports them;
/// any other break (the caller went away) as the upload broken off.
fn broken(status: Status) -> Error {
    let status = super::status::inbound(status);
    match status.code() {
        tonic::Code::ResourceExhausted => {
            Error::ResourceExhausted(format!("{}; nothing was stored", status.message()))
        }
        _ => Error::invalid(
            "stream",
            format!(
                "the upload broke off ({}); nothing was stored",
                crate::error::quote(status.message())
            ),
        ),
    }
}

type ScoreStream = Pin<Box<dyn Stream<Item = Result<pb::ScoreResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Datasets for DatasetsApi {
    async fn upload(
        &self,
        request: Request<Streaming<pb::UploadRequest>>,
    ) -> Result<Response<pb::UploadResponse>, Status> {
        let uploaded = self.upload(request.into_inner()).await;
        if let Err(e) = &uploaded
            && let Some(reason) = refusal_reason(e)
        {
            metrics::counter!(crate::telemetry::UPLOAD_REFUSALS, "reason" => reason).increment(1);
        }
        Ok(Response::new(uploaded?))
    }

    async fn list(
        &self,
        request: Request<pb::ListDatasetsRequest>,
    ) -> Result<Response<pb::ListDatasetsResponse>, Status> {
        let env = request.into_inner().env;
        let datasets = self.ctx.store.datasets((!env.is_empty()).then_some(env.as_str())).await?;
        Ok(Response::new(pb::ListDatasetsResponse {
            datasets: datasets.iter().map(convert::dataset_to_pb).collect(),
        }))
    }

    async fn get(
        &self,
        request: Request<pb::GetDatasetRequest>,
    ) -> Result<Response<pb::Dataset>, Status> {
        let r = request.into_inner();
        let info = match (r.id, r.name.as_str()) {
            (0, "") => return Err(Error::invalid("id", "give the dataset's id or its name").into()),
            (0, name) => self.ctx.store.dataset_by_name(name).await?,
            (id, _) => self.ctx.store.dataset(id).await?,
        };
        Ok(Response::new(convert::dataset_to_pb(&info)))
    }

    async fn delete(
        &self,
        request: Request<pb::DeleteDatasetRequest>,
    ) -> Result<Response<pb::DeleteDatasetResponse>, Status> {
        let removed = self.ctx.store.delete_dataset(request.into_inner().id).await?;
        Ok(Response::new(pb::DeleteDatasetResponse { trajectories_removed: removed }))
    }

    type ScoreStream = ScoreStream;

    async fn score(
        &self,
        request: Request<pb::ScoreRequest>,
    ) -> Result<Response<ScoreStream>, Status> {
        Ok(Response::new(self.score(request.into_inner()).await?))
    }

    async fn combine(
        &self,
        request: Request<pb::CombineRequest>,
    ) -> Result<Response<pb::Dataset>, Status> {
        Ok(Response::new(self.combine(request.into_inner()).await?))
    }

    type RenderStream = VideoStream;

    async fn render(
        &self,
        request: Request<pb::RenderDatasetRequest>,
    ) -> Result<Response<VideoStream>, Status> {
        Ok(Response::new(self.render(request.into_inner()).await?))
    }

    async fn generate(
        &self,
        request: Request<pb::GenerateRequest>,
    ) -> Result<Response<pb::Dataset>, Status> {
        Ok(Response::new(self.generate(request.into_inner()).await?))
    }
}
