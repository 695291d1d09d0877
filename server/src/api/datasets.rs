//! `ciql.v1.Datasets`: upload, list, get, delete, score, combine.
use std::pin::Pin;
use std::sync::Arc;

use ciql_proto::v1::{self as pb, datasets_server::Datasets, upload_request::Item};
use prost::Message as _;
use rand::SeedableRng as _;
use tokio::io::AsyncWriteExt as _;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::convert;
use super::Context;
use crate::demos::{dataset, robomimic_hdf5, robosuite_hdf5};
use crate::error::{Error, Result};
use crate::learn::confidence;
use crate::sim::registry;
use crate::store::{Format, NewDataset};

#[derive(Debug)]
pub struct DatasetsApi {
    ctx: Arc<Context>,
}

impl DatasetsApi {
    pub fn new(ctx: Arc<Context>) -> Self {
        Self { ctx }
    }

    /// Spools HDF5 chunks to a temporary file in the data folder (removed however the call
    /// ends), then parses it off the executor.
    async fn receive_hdf5(&self, stream: &mut Streaming<pb::UploadRequest>, spec: &registry::EnvSpec) -> Result<robosuite_hdf5::RecordedFile> {
        let tmp = self.ctx.data_dir.join("tmp");
        tokio::fs::create_dir_all(&tmp).await.map_err(|e| Error::Internal(e.into()))?;
        let spool = tempfile::Builder::new().prefix("upload-").suffix(".hdf5").tempfile_in(&tmp).map_err(|e| Error::Internal(e.into()))?;
        let mut file = tokio::fs::File::from_std(spool.reopen().map_err(|e| Error::Internal(e.into()))?);
        let mut total = 0u64;
        while let Some(message) = stream.message().await.map_err(broken)? {
            match message.item {
                Some(Item::Chunk(bytes)) => {
                    total += bytes.len() as u64;
                    if total > self.ctx.limits.max_upload_bytes {
                        return Err(Error::ResourceExhausted(format!("upload over the limit of {} bytes", self.ctx.limits.max_upload_bytes)));
                    }
                    file.write_all(&bytes).await.map_err(|e| Error::Internal(e.into()))?;
                }
                Some(Item::Header(_)) => return Err(Error::invalid("header", "a second header; send it once, first")),
                Some(Item::Trajectory(_)) => return Err(Error::invalid("trajectory", "format HDF5 takes file chunks, not trajectories")),
                None => return Err(Error::invalid("item", "an empty message")),
            }
        }
        if total == 0 {
            return Err(Error::invalid("chunk", "no file bytes were sent"));
        }
        file.flush().await.map_err(|e| Error::Internal(e.into()))?;
        drop(file);
        let spec = spec.clone();
        tokio::task::spawn_blocking(move || {
            let path = spool.path().to_owned();
            let read = if robomimic_hdf5::is_robomimic(&path) { robomimic_hdf5::read(&path, &spec) } else { robosuite_hdf5::read(&path) };
            read.map_err(|e| match e {
                // The spool's path means nothing to the caller.
                Error::InvalidArgument { reason, .. } => Error::invalid("chunk", reason.replace(&format!("{}: ", path.display()), "")),
                other => other,
            })
        })
        .await
        .map_err(|e| Error::Internal(e.into()))?
    }

    async fn receive_trajectories(&self, stream: &mut Streaming<pb::UploadRequest>, spec: &registry::EnvSpec) -> Result<Vec<robosuite_hdf5::RecordedDemo>> {
        let limits = self.ctx.limits.dataset;
        let mut demos = Vec::new();
        let mut total = 0u64;
        while let Some(message) = stream.message().await.map_err(broken)? {
            match message.item {
                Some(Item::Trajectory(t)) => {
                    total += t.encoded_len() as u64;
                    if total > self.ctx.limits.max_upload_bytes {
                        return Err(Error::ResourceExhausted(format!("upload over the limit of {} bytes", self.ctx.limits.max_upload_bytes)));
                    }
                    if demos.len() >= limits.max_trajectories {
                        return Err(Error::ResourceExhausted(format!("more than {} trajectories", limits.max_trajectories)));
                    }
                    let structured = dataset::Structured { name: t.name, observations: t.observations, actions: t.actions, rewards: t.rewards, labels: t.labels };
                    demos.push(dataset::from_structured(demos.len(), structured, spec, &limits)?);
                }
                Some(Item::Header(_)) => return Err(Error::invalid("header", "a second header; send it once, first")),
                Some(Item::Chunk(_)) => return Err(Error::invalid("chunk", "format TRAJECTORIES takes trajectories, not file chunks")),
                None => return Err(Error::invalid("item", "an empty message")),
            }
        }
        if demos.is_empty() {
            return Err(Error::invalid("trajectories", "no trajectories were sent"));
        }
        Ok(demos)
    }

    async fn upload(&self, mut stream: Streaming<pb::UploadRequest>) -> Result<pb::UploadResponse> {
        let header = match stream.message().await.map_err(broken)? {
            Some(pb::UploadRequest { item: Some(Item::Header(h)) }) => h,
            _ => return Err(Error::invalid("header", "the first message must be the header")),
        };
        convert::name("header.name", &header.name)?;
        let spec = registry::spec(&header.env).map_err(|e| e.within("header"))?;
        let (format, demos, source) = match pb::DatasetFormat::try_from(header.format) {
            Ok(pb::DatasetFormat::Hdf5) => {
                let file = self.receive_hdf5(&mut stream, &spec).await?;
                dataset::check_recorded(&file.demos, &spec, &self.ctx.limits.dataset)?;
                (Format::Hdf5, file.demos, serde_json::json!({ "file_env": file.env, "env_args": file.env_args }))
            }
            Ok(pb::DatasetFormat::Trajectories) => (Format::Trajectories, self.receive_trajectories(&mut stream, &spec).await?, serde_json::json!({})),
            _ => return Err(Error::invalid("header.format", format!("{} is not HDF5 or TRAJECTORIES", header.format))),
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
        Ok(pb::UploadResponse { dataset: Some(convert::dataset_to_pb(&info)), existing })
    }

    async fn combine(&self, r: pb::CombineRequest) -> Result<pb::Dataset> {
        convert::name("name", &r.name)?;
        if r.dataset_ids.is_empty() {
            return Err(Error::invalid("dataset_ids", "name at least one dataset"));
        }
        let mut parts = Vec::new();
        for &id in &r.dataset_ids {
            parts.push(self.ctx.store.dataset(id).await?);
        }
        let env = parts[0].env.clone();
        if let Some(other) = parts.iter().find(|p| p.env != env) {
            return Err(Error::FailedPrecondition(format!("dataset and env disagree: dataset {} is {}, dataset {} is {}", parts[0].id, env, other.id, other.env)));
        }
        let k = parts.len();
        let mut rng = r.seed.map(rand_chacha::ChaCha8Rng::seed_from_u64);
        let mut picks = Vec::with_capacity(k);
        for (i, part) in parts.iter().enumerate() {
            let have = part.lengths.len();
            let want = if r.total == 0 { have } else { r.total as usize / k + usize::from(i < r.total as usize % k) };
            if want > have {
                return Err(Error::FailedPrecondition(format!("dataset {} has {have} trajectories; the combination needs {want} of it", part.id)));
            }
            let positions: Vec<usize> = match rng.as_mut() {
                Some(rng) => {
                    let mut p = rand::seq::index::sample(rng, have, want).into_vec();
                    p.sort_unstable();
                    p
                }
                None => (0..want).collect(),
            };
            picks.push((part.id, positions));
        }
        let (info, _) = self.ctx.store.insert_combination(&r.name, &env, &r.description, &picks).await?;
        Ok(convert::dataset_to_pb(&info))
    }

    async fn generate(&self, r: pb::GenerateRequest) -> Result<pb::Dataset> {
        use crate::demos::scripted;
        convert::name("name", &r.name)?;
        let env = if r.env.is_empty() { "iiwa-lift-v1" } else { r.env.as_str() };
        let spec = registry::spec(env)?;
        if spec.id != "iiwa-lift-v1" {
            return Err(Error::invalid("env", format!("{env}: the scripted demonstrator drives iiwa-lift-v1 only")));
        }
        let quality = scripted::Quality::parse(&r.quality)?;
        if !(1..=MAX_GENERATED).contains(&r.count) {
            return Err(Error::invalid("count", format!("{} is outside 1..={MAX_GENERATED}", r.count)));
        }
        let (assets, seed, count) = (self.ctx.assets.clone(), r.seed, r.count as usize);
        let (demos, drawn) = tokio::task::spawn_blocking(move || {
            let compiled = registry::CompiledEnv::build("iiwa-lift-v1", seed, &assets)?;
            scripted::generate_set(&compiled, quality, count, seed)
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

    async fn score(&self, r: pb::ScoreRequest) -> Result<Vec<pb::ScoreResponse>> {
        let params = convert::confidence_from_pb(r.params.as_ref(), "params")?;
        let info = self.ctx.store.dataset(r.dataset_id).await?;
        let spec = registry::spec(&info.env)?;
        let demos = self.ctx.store.dataset_demos(r.dataset_id).await?;
        let (weights, summary) = tokio::task::spawn_blocking(move || -> Result<_> {
            let weights = confidence::score_demos(&demos, &spec, &params)?;
            let flat: Vec<f64> = weights.iter().flatten().copied().collect();
            let labels: Option<Vec<bool>> = demos.iter().map(|d| d.labels.clone()).collect::<Option<Vec<_>>>().map(|l| l.concat());
            let summary = confidence::summarise(&flat, labels.as_deref());
            let eef = spec.slice(&spec.confidence_eef).expect("scoring checked the slice");
            let paths: Vec<(String, Vec<f64>)> = demos
                .iter()
                .map(|d| (d.name.clone(), d.states.chunks_exact(d.state_dim).flat_map(|row| row[eef.clone()].to_vec()).collect()))
                .collect();
            Ok((paths.into_iter().zip(weights).collect::<Vec<_>>(), summary))
        })
        .await
        .map_err(|e| Error::Internal(e.into()))??;
        let run_id = self.ctx.store.insert_confidence_run(r.dataset_id, &serde_json::to_value(params).expect("params"), &serde_json::to_value(&summary).expect("summary")).await?;
        let mut out = vec![pb::ScoreResponse { item: Some(pb::score_response::Item::Summary(convert::score_summary_to_pb(run_id, &summary, &params))) }];
        if r.include_weights {
            out.extend(weights.into_iter().enumerate().map(|(index, ((name, eef_positions), weights))| pb::ScoreResponse {
                item: Some(pb::score_response::Item::Weights(pb::TrajectoryWeights { index: index as u32, name, weights, eef_positions })),
            }));
        }
        Ok(out)
    }
}

/// A stream that broke before its end (the caller went away or sent garbage).
fn broken(status: Status) -> Error {
    Error::invalid("stream", format!("the upload broke off ({}); nothing was stored", status.message()))
}

/// Trajectories one Generate call may ask for.
const MAX_GENERATED: u32 = 1000;

type ScoreStream = Pin<Box<dyn Stream<Item = Result<pb::ScoreResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Datasets for DatasetsApi {
    async fn upload(&self, request: Request<Streaming<pb::UploadRequest>>) -> Result<Response<pb::UploadResponse>, Status> {
        Ok(Response::new(self.upload(request.into_inner()).await?))
    }

    async fn list(&self, request: Request<pb::ListDatasetsRequest>) -> Result<Response<pb::ListDatasetsResponse>, Status> {
        let env = request.into_inner().env;
        let datasets = self.ctx.store.datasets((!env.is_empty()).then_some(env.as_str())).await?;
        Ok(Response::new(pb::ListDatasetsResponse { datasets: datasets.iter().map(convert::dataset_to_pb).collect() }))
    }

    async fn get(&self, request: Request<pb::GetDatasetRequest>) -> Result<Response<pb::Dataset>, Status> {
        let r = request.into_inner();
        let info = match (r.id, r.name.as_str()) {
            (0, "") => return Err(Error::invalid("id", "give the dataset's id or its name").into()),
            (0, name) => self.ctx.store.dataset_by_name(name).await?,
            (id, _) => self.ctx.store.dataset(id).await?,
        };
        Ok(Response::new(convert::dataset_to_pb(&info)))
    }

    async fn delete(&self, request: Request<pb::DeleteDatasetRequest>) -> Result<Response<pb::DeleteDatasetResponse>, Status> {
        let removed = self.ctx.store.delete_dataset(request.into_inner().id).await?;
        Ok(Response::new(pb::DeleteDatasetResponse { trajectories_removed: removed }))
    }

    type ScoreStream = ScoreStream;

    async fn score(&self, request: Request<pb::ScoreRequest>) -> Result<Response<ScoreStream>, Status> {
        let messages = self.score(request.into_inner()).await?;
        Ok(Response::new(Box::pin(tokio_stream::iter(messages.into_iter().map(Ok)))))
    }

    async fn combine(&self, request: Request<pb::CombineRequest>) -> Result<Response<pb::Dataset>, Status> {
        Ok(Response::new(self.combine(request.into_inner()).await?))
    }

    async fn generate(&self, request: Request<pb::GenerateRequest>) -> Result<Response<pb::Dataset>, Status> {
        Ok(Response::new(self.generate(request.into_inner()).await?))
    }
}
