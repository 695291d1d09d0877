//! `ciql ui`: a read-mostly web dashboard of any ciqld, served by the thin client over
//! HTTP (axum), talking gRPC to ciqld as every other command does — as `tensorboard` or
//! `mlflow ui` run beside the data. Pages are rendered on the server (maud); live updates
//! arrive as Server-Sent Events; the charts are drawn in the browser by uPlot, vendored
//! from the npm registry (client/ui/vendor) and served from here, so the browser fetches
//! nothing from elsewhere.
//!
//! The dashboard holds no secret of its own: each browser (or script) presents ciqld's
//! bearer token, as an `Authorization: Bearer` header or through the login page's HttpOnly,
//! SameSite=Strict cookie, and every call to ciqld carries it, so ciqld decides what is
//! allowed exactly as for the CLI. Every route but the login page asks ciqld first.
use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use tonic::transport::Channel;

mod auth;
mod live;
mod media;
mod pages;

pub use auth::Token;

#[derive(Debug, clap::Args)]
pub struct UiArgs {
    /// Address to serve the dashboard on. Keep it on loopback (the default) or behind a
    /// proxy with TLS: the token travels in every request.
    #[arg(long, env = "CIQL_UI_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Other names browsers reach the dashboard by, as HOST or HOST:PORT (a proxy's public
    /// name; repeat or separate with commas). Requests for any other Host are refused, so a
    /// page of another site cannot reach the dashboard through a rebound DNS name. The
    /// listen address, and localhost where it listens on loopback or every interface, are
    /// always allowed.
    #[arg(long, env = "CIQL_UI_PUBLIC_HOST", value_delimiter = ',')]
    pub public_host: Vec<String>,
    /// Rendered videos kept (on disk, in a temporary folder) for replaying without
    /// rendering again; the oldest is dropped first.
    #[arg(long, default_value_t = 32)]
    pub video_cache: usize,
}

/// What every handler shares: the channel to ciqld and the dashboard's caches.
#[derive(Clone)]
pub struct Ui {
    inner: Arc<Inner>,
}

struct Inner {
    channel: Channel,
    addr: String,
    auth: auth::Checked,
    /// The Host values (and Origin authorities) this dashboard answers to, lowercase.
    hosts: Vec<String>,
    videos: media::Videos,
    scores: live::Scores,
    curves: live::KeptCurves,
}

impl Ui {
    fn channel(&self) -> Channel {
        self.inner.channel.clone()
    }
}

/// A failed page or endpoint: ciqld's status as HTTP, with its message.
pub enum UiError {
    Status(tonic::Status),
    BadRequest(String),
    Internal(anyhow::Error),
}

impl From<tonic::Status> for UiError {
    fn from(s: tonic::Status) -> Self {
        UiError::Status(s)
    }
}

impl From<anyhow::Error> for UiError {
    fn from(e: anyhow::Error) -> Self {
        match e.downcast::<tonic::Status>() {
            Ok(s) => UiError::Status(s),
            Err(e) => UiError::Internal(e),
        }
    }
}

impl IntoResponse for UiError {
    fn into_response(self) -> Response {
        use tonic::Code;
        let (status, text) = match self {
            UiError::Status(s) => {
                let status = match s.code() {
                    Code::InvalidArgument | Code::OutOfRange => StatusCode::BAD_REQUEST,
                    Code::NotFound => StatusCode::NOT_FOUND,
                    Code::Unauthenticated => StatusCode::UNAUTHORIZED,
                    Code::PermissionDenied => StatusCode::FORBIDDEN,
                    Code::FailedPrecondition | Code::AlreadyExists | Code::Aborted => {
                        StatusCode::CONFLICT
                    }
                    Code::ResourceExhausted => StatusCode::TOO_MANY_REQUESTS,
                    Code::Unavailable | Code::DeadlineExceeded => StatusCode::BAD_GATEWAY,
                    _ => StatusCode::INTERNAL_SERVER_ERROR,
                };
                (status, format!("ciqld: {:?}: {}", s.code(), s.message()))
            }
            UiError::BadRequest(m) => (StatusCode::BAD_REQUEST, m),
            UiError::Internal(e) => (StatusCode::INTERNAL_SERVER_ERROR, format!("{e:#}")),
        };
        (status, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], text).into_response()
    }
}

pub type UiResult<T> = Result<T, UiError>;

/// The dashboard's routes. Every one but `/login` passes [`auth::require`] first.
fn router(ui: Ui) -> Router {
    Router::new()
        .route("/", get(|| async { axum::response::Redirect::to("/jobs") }))
        .route("/jobs", get(pages::jobs))
        .route("/jobs/events", get(live::jobs))
        .route("/jobs/{id}", get(pages::job))
        .route("/jobs/{id}/curves.json", get(live::curves))
        .route("/jobs/{id}/events", get(live::job_events))
        .route("/jobs/{id}/{action}", post(live::job_action))
        .route("/datasets", get(pages::datasets))
        .route("/datasets/{id}", get(pages::dataset))
        .route("/datasets/{id}/confidence.json", get(live::confidence))
        .route("/datasets/{id}/trajectories/{index}/replay.mp4", get(media::replay))
        .route("/sweeps", get(pages::sweeps))
        .route("/sweeps/{id}", get(pages::sweep))
        .route("/sweeps/{id}/curves.json", get(live::sweep_curves))
        .route("/policies", get(pages::policies))
        .route("/policies/{id}", get(pages::policy))
        .route("/policies/{id}/act", post(live::act))
        .route("/policies/{id}/rollout.mp4", get(media::rollout))
        .route("/assets/{name}", get(pages::asset))
        .route("/logout", get(auth::logout))
        .layer(axum::middleware::from_fn_with_state(ui.clone(), auth::require))
        .route("/login", get(auth::login_page).post(auth::login))
        .layer(axum::middleware::from_fn_with_state(ui.clone(), auth::known_host))
        .with_state(ui)
}

/// Serves the dashboard on `args.listen` until Ctrl-C or SIGTERM; prints the address it
/// listens on first (`ciql ui: listening on http://ADDR`, port 0 resolved).
pub async fn serve(channel: Channel, addr: String, args: &UiArgs) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(args.listen)
        .await
        .map_err(|e| anyhow::anyhow!("--listen {}: {e}", args.listen))?;
    let local = listener.local_addr()?;
    let ui = Ui {
        inner: Arc::new(Inner {
            channel,
            addr,
            auth: auth::Checked::default(),
            hosts: auth::hosts(local, &args.public_host),
            videos: media::Videos::new(args.video_cache)?,
            scores: live::Scores::default(),
            curves: live::KeptCurves::default(),
        }),
    };
    println!("ciql ui: listening on http://{local} (ciqld at {})", ui.inner.addr);
    use std::io::Write as _;
    std::io::stdout().flush()?;
    let shutdown = async {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing the SIGTERM handler");
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    };
    // No graceful drain: the live pages' event streams never end by themselves, and the
    // dashboard writes nothing of its own that a stop could cut short.
    tokio::select! {
        served = axum::serve(listener, router(ui)) => served?,
        () = shutdown => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use sha2::{Digest as _, Sha256};

    #[test]
    fn the_vendored_javascript_is_the_npm_registrys_as_its_sums_record() {
        let sums = include_str!("../../ui/vendor/uplot-1.6.32/SHA256SUMS");
        let files: [(&str, &[u8]); 3] = [
            ("uPlot.iife.min.js", include_bytes!("../../ui/vendor/uplot-1.6.32/uPlot.iife.min.js")),
            ("uPlot.min.css", include_bytes!("../../ui/vendor/uplot-1.6.32/uPlot.min.css")),
            ("LICENSE", include_bytes!("../../ui/vendor/uplot-1.6.32/LICENSE")),
        ];
        for (name, bytes) in files {
            let digest = hex::encode(Sha256::digest(bytes));
            assert!(
                sums.lines().any(|l| l == format!("{digest}  {name}")),
                "{name} is not the file scripts/vendor_js.sh fetched (sha256 {digest})"
            );
        }
    }

    #[test]
    fn a_jobs_query_names_the_field_it_refuses() {
        use super::pages::JobsQuery;
        let q = |state: Option<&str>, limit| JobsQuery { state: state.map(str::to_owned), limit };
        assert_eq!(q(None, None).request().ok().unwrap().limit, 100);
        assert_eq!(q(Some("running"), Some(5)).request().ok().unwrap().states.len(), 1);
        for (query, field) in [
            (q(Some("done"), None), "state"),
            (q(None, Some(0)), "limit"),
            (q(None, Some(5000)), "limit"),
        ] {
            match query.request() {
                Err(super::UiError::BadRequest(m)) => assert!(m.starts_with(field), "{m}"),
                _ => panic!("accepted a bad {field}"),
            }
        }
    }
}
