//! Who may see the dashboard: whoever ciqld accepts. The token comes from an
//! `Authorization: Bearer` header (scripts) or the `ciql_token` cookie the login page sets
//! (HttpOnly, SameSite=Strict, never in a URL); each request asks ciqld (System/GetInfo)
//! whether it is good, remembered for a few seconds, and every call on the request's behalf
//! carries it again.
use std::collections::HashMap;
use std::time::{Duration, Instant};

use axum::extract::{FromRequestParts, Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header, request::Parts};
use axum::middleware::Next;
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum_extra::extract::cookie::{Cookie, CookieJar, SameSite};
use ciql_proto::v1 as pb;
use sha2::{Digest as _, Sha256};
use tokio::sync::Mutex;

use super::Ui;

const COOKIE: &str = "ciql_token";
/// How long ciqld's answer about one token is trusted without asking again.
const TRUST: Duration = Duration::from_secs(10);

/// The bearer token a request presents, if any.
#[derive(Clone, Default)]
pub struct Token(pub Option<String>);

impl Token {
    fn of(headers: &HeaderMap) -> Token {
        let bearer = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim)
            .filter(|t| !t.is_empty());
        if let Some(t) = bearer {
            return Token(Some(t.to_owned()));
        }
        let jar = CookieJar::from_headers(headers);
        Token(jar.get(COOKIE).map(|c| c.value().to_owned()).filter(|t| !t.is_empty()))
    }

    /// `message` as a gRPC request carrying the token.
    pub fn request<T>(&self, message: T) -> Result<tonic::Request<T>, tonic::Status> {
        let mut request = tonic::Request::new(message);
        if let Some(t) = &self.0 {
            let value = format!("Bearer {t}")
                .parse()
                .map_err(|_| tonic::Status::unauthenticated("the token is not a header value"))?;
            request.metadata_mut().insert("authorization", value);
        }
        Ok(request)
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Token {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(Token::of(&parts.headers))
    }
}

/// Tokens ciqld accepted lately (by their sha256), with when it said so.
#[derive(Default)]
pub struct Checked(Mutex<HashMap<[u8; 32], Instant>>);

enum Verdict {
    Accepted,
    Refused(String),
    Unreachable(tonic::Status),
}

impl Ui {
    async fn verdict(&self, token: &Token) -> Verdict {
        let key: [u8; 32] = Sha256::digest(token.0.as_deref().unwrap_or("").as_bytes()).into();
        {
            let mut seen = self.inner.auth.0.lock().await;
            seen.retain(|_, at| at.elapsed() < TRUST);
            if seen.contains_key(&key) {
                return Verdict::Accepted;
            }
        }
        let mut system = pb::system_client::SystemClient::new(self.channel());
        let answer = match token.request(pb::GetInfoRequest {}) {
            Ok(r) => system.get_info(r).await,
            Err(s) => Err(s),
        };
        match answer {
            Ok(_) => {
                self.inner.auth.0.lock().await.insert(key, Instant::now());
                Verdict::Accepted
            }
            Err(s)
                if matches!(
                    s.code(),
                    tonic::Code::Unauthenticated | tonic::Code::PermissionDenied
                ) =>
            {
                Verdict::Refused(s.message().to_owned())
            }
            Err(s) => Verdict::Unreachable(s),
        }
    }
}

/// Whether the request is a browser's page load (refusals redirect to the login page)
/// rather than a script's or an endpoint's (refusals are 401).
fn wants_page(request: &Request) -> bool {
    request.method() == Method::GET
        && request
            .headers()
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|a| a.contains("text/html"))
}

/// The middleware in front of every route but the login page: ciqld must accept the
/// request's token (or need none); a request that changes something must come from the
/// dashboard's own pages (its Origin, when sent, names this host).
pub async fn require(State(ui): State<Ui>, request: Request, next: Next) -> Response {
    if request.method() != Method::GET && !same_origin(request.headers(), &ui.inner.hosts) {
        return (StatusCode::FORBIDDEN, "a request from another site's page is refused")
            .into_response();
    }
    match ui.verdict(&Token::of(request.headers())).await {
        Verdict::Accepted => next.run(request).await,
        Verdict::Refused(_) if wants_page(&request) => Redirect::to("/login").into_response(),
        Verdict::Refused(why) => (
            StatusCode::UNAUTHORIZED,
            [(header::WWW_AUTHENTICATE, "Bearer")],
            format!(
                "ciqld refused the request ({why}): send its token as `Authorization: Bearer \
                 TOKEN`, or log in at /login"
            ),
        )
            .into_response(),
        Verdict::Unreachable(s) => (
            StatusCode::BAD_GATEWAY,
            format!("ciqld at {} does not answer: {:?}: {}", ui.inner.addr, s.code(), s.message()),
        )
            .into_response(),
    }
}

/// The Host values the dashboard listening on `local` answers to: that address, localhost's
/// names where it listens on loopback or on every interface, and `public` (lowercase).
pub fn hosts(local: std::net::SocketAddr, public: &[String]) -> Vec<String> {
    let port = local.port();
    let mut hosts = vec![local.to_string()];
    if local.ip().is_loopback() || local.ip().is_unspecified() {
        hosts.extend([
            format!("localhost:{port}"),
            format!("127.0.0.1:{port}"),
            format!("[::1]:{port}"),
        ]);
    }
    hosts.extend(public.iter().map(|h| h.trim().to_ascii_lowercase()).filter(|h| !h.is_empty()));
    hosts.sort();
    hosts.dedup();
    hosts
}

/// The outermost middleware: a request must name one of the dashboard's own hosts. A page
/// of another site that rebinds its DNS name to this address sends its own name as Host,
/// and is refused before anything else happens.
pub async fn known_host(State(ui): State<Ui>, request: Request, next: Next) -> Response {
    let host = request.headers().get(header::HOST).and_then(|v| v.to_str().ok()).unwrap_or("");
    if !ui.inner.hosts.iter().any(|h| h.eq_ignore_ascii_case(host)) {
        return (
            StatusCode::MISDIRECTED_REQUEST,
            format!(
                "this dashboard does not answer to Host {host:?}: it answers to {} (ciql ui \
                 --public-host adds a name)",
                ui.inner.hosts.join(", ")
            ),
        )
            .into_response();
    }
    next.run(request).await
}

/// Whether a request that changes something comes from the dashboard's own pages: its
/// Origin, when the browser sends one, names one of the dashboard's hosts (a proxy may
/// rewrite Host, so not Host itself).
fn same_origin(headers: &HeaderMap, hosts: &[String]) -> bool {
    let Some(origin) = headers.get(header::ORIGIN).and_then(|v| v.to_str().ok()) else {
        return true;
    };
    origin
        .split_once("://")
        .is_some_and(|(_, authority)| hosts.iter().any(|h| h.eq_ignore_ascii_case(authority)))
}

pub async fn login_page() -> Html<String> {
    Html(login_html(None).into_string())
}

#[derive(serde::Deserialize)]
pub struct LoginForm {
    token: String,
}

/// Checks the token with ciqld; a good one is set as the cookie and the browser goes on to
/// the jobs.
pub async fn login(
    State(ui): State<Ui>,
    jar: CookieJar,
    headers: HeaderMap,
    axum::Form(form): axum::Form<LoginForm>,
) -> Response {
    if !same_origin(&headers, &ui.inner.hosts) {
        return (StatusCode::FORBIDDEN, "a login from another site's page is refused")
            .into_response();
    }
    let token = Token(Some(form.token.trim().to_owned()).filter(|t| !t.is_empty()));
    match ui.verdict(&token).await {
        Verdict::Accepted => {
            let cookie = Cookie::build((COOKIE, token.0.unwrap_or_default()))
                .http_only(true)
                .same_site(SameSite::Strict)
                .path("/")
                .build();
            (jar.add(cookie), Redirect::to("/jobs")).into_response()
        }
        Verdict::Refused(why) => (
            StatusCode::UNAUTHORIZED,
            Html(login_html(Some(&format!("ciqld refused this token: {why}"))).into_string()),
        )
            .into_response(),
        Verdict::Unreachable(s) => (
            StatusCode::BAD_GATEWAY,
            Html(
                login_html(Some(&format!("ciqld does not answer: {}", s.message()))).into_string(),
            ),
        )
            .into_response(),
    }
}

pub async fn logout(jar: CookieJar) -> Response {
    (jar.remove(Cookie::build(COOKIE).path("/")), Redirect::to("/login")).into_response()
}

/// The login page: styled inline, since nothing else is served before the token is known.
fn login_html(error: Option<&str>) -> maud::Markup {
    maud::html! {
        (maud::DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                title { "ciql: log in" }
                style { "body{font-family:system-ui,sans-serif;max-width:28rem;margin:4rem auto}\
                         input{width:100%;padding:.5rem;margin:.5rem 0;box-sizing:border-box}\
                         .error{color:#b00020}" }
            }
            body {
                h1 { "ciql" }
                p { "ciqld asks for its bearer token (" code { "ciqld serve --token-file" } "). \
                     It is kept in an HttpOnly cookie of this site only." }
                @if let Some(e) = error { p.error id="login-error" { (e) } }
                form method="post" action="/login" {
                    label for="token" { "Token" }
                    input type="password" name="token" id="token" autocomplete="current-password" autofocus;
                    input type="submit" id="login" value="Log in";
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.append(*k, v.parse().unwrap());
        }
        h
    }

    #[test]
    fn the_token_comes_from_the_bearer_header_else_the_cookie_never_from_elsewhere() {
        let of = |pairs: &[(&'static str, &str)]| Token::of(&headers(pairs)).0;
        assert_eq!(of(&[("authorization", "Bearer abc")]), Some("abc".into()));
        assert_eq!(of(&[("cookie", "x=1; ciql_token=def")]), Some("def".into()));
        assert_eq!(
            of(&[("authorization", "Bearer abc"), ("cookie", "ciql_token=def")]),
            Some("abc".into()),
            "a script's header wins over a browser's cookie"
        );
        assert_eq!(of(&[("authorization", "Basic abc")]), None);
        assert_eq!(of(&[("authorization", "Bearer ")]), None);
        assert_eq!(of(&[("cookie", "ciql_token=")]), None);
        assert_eq!(of(&[("cookie", "other=abc")]), None);
    }

    #[test]
    fn a_change_from_another_sites_page_is_told_apart_by_its_origin() {
        let allowed = hosts("127.0.0.1:8080".parse().unwrap(), &["ciql.lab.example".into()]);
        let h = |origin: Option<&str>| {
            let pairs: Vec<(&'static str, &str)> =
                origin.map(|o| ("origin", o)).into_iter().collect();
            same_origin(&headers(&pairs), &allowed)
        };
        assert!(h(None), "no Origin: a script or an old browser");
        assert!(h(Some("http://127.0.0.1:8080")));
        assert!(h(Some("http://localhost:8080")));
        assert!(h(Some("https://ciql.lab.example")), "behind a proxy by its public name");
        assert!(!h(Some("http://evil.example")));
        assert!(!h(Some("http://127.0.0.1:8081")));
        assert!(!h(Some("null")));
    }

    #[test]
    fn the_hosts_are_the_listen_address_localhost_on_loopback_and_the_public_names() {
        let on = |addr: &str, public: &[&str]| {
            hosts(addr.parse().unwrap(), &public.iter().map(|s| s.to_string()).collect::<Vec<_>>())
        };
        assert_eq!(on("127.0.0.1:8080", &[]), ["127.0.0.1:8080", "[::1]:8080", "localhost:8080"]);
        assert!(on("0.0.0.0:8080", &[]).contains(&"localhost:8080".to_owned()));
        assert_eq!(on("10.0.0.5:8080", &["Ciql.Lab"]), ["10.0.0.5:8080", "ciql.lab"]);
    }

    #[test]
    fn the_token_travels_to_ciqld_as_a_bearer_header() {
        let r = Token(Some("abc".into())).request(()).unwrap();
        assert_eq!(r.metadata().get("authorization").unwrap(), "Bearer abc");
        assert!(Token(None).request(()).unwrap().metadata().get("authorization").is_none());
        assert!(Token(Some("a\nb".into())).request(()).is_err());
    }
}
