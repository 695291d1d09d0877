//! Videos on demand: ciqld renders (Policies/Render, Datasets/Render), the dashboard writes
//! the MP4 into its own temporary folder (under a temporary name, renamed once whole) and
//! serves the file with range requests, as a browser's video element asks. The last
//! `--video-cache` videos are kept, so replaying one does not render it again.
use std::collections::VecDeque;
use std::io::Write as _;
use std::path::PathBuf;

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
}

impl Videos {
    pub fn new(capacity: usize) -> anyhow::Result<Self> {
        let dir = tempfile::Builder::new()
            .prefix("ciql-ui-videos-")
            .tempdir()
            .map_err(|e| anyhow::anyhow!("creating the video folder: {e}"))?;
        Ok(Self { dir, capacity: capacity.max(1), kept: Mutex::new(VecDeque::new()) })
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
        let path = self.path(key);
        if self.kept.lock().await.iter().any(|k| k == key) && path.exists() {
            return Ok(path);
        }
        let mut stream = stream.await?;
        let mut file = tempfile::NamedTempFile::new_in(self.dir.path())
            .map_err(|e| UiError::Internal(anyhow::anyhow!("creating a video file: {e}")))?;
        let mut whole = false;
        while let Some(chunk) = stream.message().await? {
            if chunk.index != 0 {
                break;
            }
            file.write_all(&chunk.data)
                .map_err(|e| UiError::Internal(anyhow::anyhow!("writing a video: {e}")))?;
            if chunk.summary.is_some() {
                whole = true;
                break;
            }
        }
        if !whole {
            return Err(UiError::Internal(anyhow::anyhow!(
                "ciqld's video ended before its last chunk"
            )));
        }
        file.persist(&path)
            .map_err(|e| UiError::Internal(anyhow::anyhow!("keeping a video: {e}")))?;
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
