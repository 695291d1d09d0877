//! Videos on demand: ciqld renders (Policies/Render, Datasets/Render), the dashboard writes
//! the MP4 into its own temporary folder (under a temporary name, renamed once whole) and
//! serves the file with range requests, as a browser's video element asks. The last
//! `--video-cache` videos are kept, so replaying one does not render it again; two requests
//! for one video share one render; a refusal is remembered for half a minute.
use std::collections::{HashMap, VecDeque};
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{Path, Query, Request, State};
use axum::response::{IntoResponse, Response};
use ciql_proto::v1 as pb;
use tokio::sync::Mutex;
use tower::ServiceExt as _;
use tower_http::services::ServeFile;

use super::{Token, Ui, UiError, UiResult};

pub struct Videos {
    dir: tempfile::TempDir,
    capacity: usize,
    kept: Mutex<VecDeque<String>>,
    /// One render per video at a time: a second request for it waits, then finds it kept.
    renders: Mutex<HashMap<String, Arc<Mutex<()>>>>,
    /// Videos ciqld refused lately, with its answer: a browser asking again (a video
    /// element retries, the page asks why it failed) hears it without another render.
    failed: Mutex<HashMap<String, (Instant, tonic::Code, String)>>,
}

/// How long a refusal is answered from memory.
const FAILED_FOR: Duration = Duration::from_secs(30);

impl Videos {
    pub fn new(capacity: usize) -> anyhow::Result<Self> {
        let dir = tempfile::Builder::new()
            .prefix("ciql-ui-videos-")
            .tempdir()
            .map_err(|e| anyhow::anyhow!("creating the video folder: {e}"))?;
        Ok(Self {
            dir,
            capacity: capacity.max(1),
            kept: Mutex::new(VecDeque::new()),
            renders: Mutex::new(HashMap::new()),
            failed: Mutex::new(HashMap::new()),
        })
    }

    fn path(&self, key: &str) -> PathBuf {
        self.dir.path().join(format!("{key}.mp4"))
    }

    /// The video under `key`, rendered by `stream` unless it is kept already.
    async fn get(
        &self,
        key: &str,
        stream: impl std::future::Future<Output = UiResult<tonic::Streaming<pb::VideoChunk>>>,
    ) -> UiResult<PathBuf> {
        let turn = self.renders.lock().await.entry(key.to_owned()).or_default().clone();
        let result = {
            let _mine = turn.lock().await;
            self.get_alone(key, stream).await
        };
        let mut renders = self.renders.lock().await;
        // The map's own reference and ours: nobody else waits for this key.
        if Arc::strong_count(&turn) <= 2 {
            renders.remove(key);
        }
        result
    }

    async fn get_alone(
        &self,
        key: &str,
        stream: impl std::future::Future<Output = UiResult<tonic::Streaming<pb::VideoChunk>>>,
    ) -> UiResult<PathBuf> {
        let path = self.path(key);
        if self.kept.lock().await.iter().any(|k| k == key) && path.exists() {
            return Ok(path);
        }
        {
            let mut failed = self.failed.lock().await;
            failed.retain(|_, (at, _, _)| at.elapsed() < FAILED_FOR);
            if let Some((_, code, message)) = failed.get(key) {
                return Err(UiError::Status(tonic::Status::new(*code, message.clone())));
            }
        }
        let bytes = match read_video(stream).await {
            Ok(bytes) => bytes,
            Err(UiError::Status(s)) => {
                let entry = (Instant::now(), s.code(), s.message().to_owned());
                self.failed.lock().await.insert(key.to_owned(), entry);
                return Err(UiError::Status(s));
            }
            Err(e) => return Err(e),
        };
        // Written under a temporary name and renamed once whole, off the async thread.
        let (dir, target) = (self.dir.path().to_path_buf(), path.clone());
        tokio::task::spawn_blocking(move || -> std::io::Result<()> {
            let mut file = tempfile::NamedTempFile::new_in(dir)?;
            file.write_all(&bytes)?;
            file.persist(&target).map_err(|e| e.error)?;
            Ok(())
        })
        .await
        .map_err(|e| UiError::Internal(anyhow::anyhow!("writing a video: {e}")))?
        .map_err(|e| UiError::Internal(anyhow::anyhow!("writing a video: {e}")))?;
        let mut kept = self.kept.lock().await;
        kept.retain(|k| k != key);
        kept.push_back(key.to_owned());
        while kept.len() > self.capacity {
            if let Some(old) = kept.pop_front() {
                let _ = std::fs::remove_file(self.path(&old));
            }
        }
        Ok(path)
    }
}

/// The first video of a render stream, whole (its last chunk carries the summary).
async fn read_video(
    stream: impl std::future::Future<Output = UiResult<tonic::Streaming<pb::VideoChunk>>>,
) -> UiResult<Vec<u8>> {
    let mut stream = stream.await?;
    let mut bytes = Vec::new();
    while let Some(chunk) = stream.message().await? {
        if chunk.index != 0 {
            break;
        }
        bytes.extend_from_slice(&chunk.data);
        if chunk.summary.is_some() {
            return Ok(bytes);
        }
    }
    Err(UiError::Internal(anyhow::anyhow!("ciqld's video ended before its last chunk")))
}

async fn serve(path: PathBuf, request: Request) -> Response {
    match ServeFile::new_with_mime(path, &"video/mp4".parse().expect("a mime type"))
        .oneshot(request)
        .await
    {
        Ok(r) => r.map(Body::new).into_response(),
        Err(e) => UiError::Internal(anyhow::anyhow!("serving a video: {e}")).into_response(),
    }
}

#[derive(serde::Deserialize, Default)]
pub struct RolloutQuery {
    checkpoint: Option<String>,
    seed: Option<u64>,
    /// Actions in the episode (it ends early once the cube is lifted); ciqld bounds it.
    horizon: Option<u32>,
}

/// One episode of the policy, rendered by ciqld (the first time).
pub async fn rollout(
    State(ui): State<Ui>,
    token: Token,
    Path(id): Path<i64>,
    Query(q): Query<RolloutQuery>,
    request: Request,
) -> Response {
    let checkpoint = q.checkpoint.unwrap_or_else(|| "best".into());
    if !matches!(checkpoint.as_str(), "best" | "last") {
        return UiError::BadRequest(format!("checkpoint {checkpoint:?}: expected best or last"))
            .into_response();
    }
    let seed = q.seed.unwrap_or(0);
    let horizon = q.horizon.unwrap_or(0);
    let key = format!("policy-{id}-{checkpoint}-{seed}-{horizon}");
    let render = async {
        let mut client = pb::policies_client::PoliciesClient::new(ui.channel());
        let r = pb::RenderPolicyRequest {
            policy_id: id,
            checkpoint,
            episodes: 1,
            seed: Some(seed),
            horizon,
            video: None,
        };
        Ok(client.render(token.request(r)?).await?.into_inner())
    };
    match ui.inner.videos.get(&key, render).await {
        Ok(path) => serve(path, request).await,
        Err(e) => e.into_response(),
    }
}

/// A trajectory of a dataset replayed with its confidence timeline, rendered by ciqld.
pub async fn replay(
    State(ui): State<Ui>,
    token: Token,
    Path((id, index)): Path<(i64, u32)>,
    request: Request,
) -> Response {
    let key = format!("dataset-{id}-{index}");
    let render = async {
        let mut client = pb::datasets_client::DatasetsClient::new(ui.channel());
        let r = pb::RenderDatasetRequest {
            dataset_id: id,
            trajectories: vec![index],
            ..Default::default()
        };
        Ok(client.render(token.request(r)?).await?.into_inner())
    };
    match ui.inner.videos.get(&key, render).await {
        Ok(path) => serve(path, request).await,
        Err(e) => e.into_response(),
    }
}
