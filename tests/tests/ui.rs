//! The web dashboard (`ciql ui`) against a real ciqld with a token: plain HTTP for what is
//! refused without it, and a real headless Chromium (Debian's chromium and chromium-driver,
//! which `make deps` installs) driven over WebDriver for the live pages, a video and a
//! cancel from the page, checked in the store.
use std::io::{BufRead as _, BufReader, Read as _, Write as _};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::grpc::{Clients, quick_settings, trajectory};
use ciql_tests::{Server, command};
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::json;

const TOKEN: &str = "s3cret-dashboard";

/// A `ciql ui` child process on a free port; killed when dropped.
struct Dashboard {
    child: Child,
    url: String,
}

impl Dashboard {
    fn start(server: &Server) -> Dashboard {
        let mut child = command("ciql")
            .args(["--addr", &server.url, "ui", "--listen", "127.0.0.1:0"])
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawning ciql ui");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("piped stdout"))
            .read_line(&mut line)
            .expect("reading ciql ui's first line");
        let addr = line
            .strip_prefix("ciql ui: listening on ")
            .and_then(|rest| rest.split_whitespace().next())
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"));
        Dashboard { child, url: addr.to_owned() }
    }

    fn host(&self) -> &str {
        self.url.trim_start_matches("http://")
    }
}

impl Drop for Dashboard {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One HTTP/1.1 exchange over a plain socket: (status, head, body).
fn http(
    host: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String, String) {
    let mut stream = TcpStream::connect(host).expect("connecting to the dashboard");
    stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut request = format!("{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n");
    for (k, v) in headers {
        request.push_str(&format!("{k}: {v}\r\n"));
    }
    request.push_str(&format!("Content-Length: {}\r\n\r\n{body}", body.len()));
    stream.write_all(request.as_bytes()).unwrap();
    let mut answer = Vec::new();
    // An event stream never ends: the head and the first bytes are enough for a status.
    let mut buf = [0u8; 65536];
    loop {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => answer.extend_from_slice(&buf[..n]),
            Err(e) if answer.is_empty() => panic!("reading {path}: {e}"),
            Err(_) => break,
        }
        if path.ends_with("/events") && answer.windows(4).any(|w| w == b"\r\n\r\n") {
            break;
        }
    }
    let text = String::from_utf8_lossy(&answer).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status =
        head.split_whitespace().nth(1).and_then(|s| s.parse().ok()).expect("a status line");
    (status, head.to_owned(), body.to_owned())
}

/// Every page and endpoint of the dashboard, as a browser or script would ask for them.
const ROUTES: &[(&str, &str)] = &[
    ("GET", "/"),
    ("GET", "/jobs"),
    ("GET", "/jobs/events"),
    ("GET", "/jobs/1"),
    ("GET", "/jobs/1/curves.json"),
    ("GET", "/jobs/1/events"),
    ("POST", "/jobs/1/cancel"),
    ("POST", "/jobs/1/hold"),
    ("POST", "/jobs/1/release"),
    ("GET", "/datasets"),
    ("GET", "/datasets/1"),
    ("GET", "/datasets/1/confidence.json"),
    ("GET", "/datasets/1/trajectories/0/replay.mp4"),
    ("GET", "/sweeps"),
    ("GET", "/sweeps/1"),
    ("GET", "/sweeps/1/curves.json"),
    ("GET", "/policies"),
    ("GET", "/policies/1"),
    ("POST", "/policies/1/act"),
    ("GET", "/policies/1/rollout.mp4"),
    ("GET", "/assets/app.js"),
    ("GET", "/assets/uPlot.iife.min.js"),
    ("GET", "/logout"),
];

#[tokio::test]
async fn without_the_token_every_page_and_endpoint_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--token", TOKEN]);
    let mut c = Clients::new(server.channel().await, Some(TOKEN));
    let (dataset, job, _policy) = c.trained_policy().await;
    assert_eq!((dataset, job), (1, 1), "the routes above name dataset 1 and job 1");
    let ui = Dashboard::start(&server);
    let host = ui.host();
    let wrong = "Bearer not-the-token";
    for (method, path) in ROUTES {
        // A script: 401, naming how to authenticate; a wrong token is no better.
        for auth in [None, Some(wrong)] {
            let headers: Vec<(&str, &str)> = auth.iter().map(|a| ("Authorization", *a)).collect();
            let (status, head, body) = http(host, method, path, &headers, "");
            assert_eq!(status, 401, "{method} {path} with {auth:?}: {head}\n{body}");
            assert!(body.contains("Authorization: Bearer"), "{method} {path}: {body}");
        }
        // A browser's page load goes to the login page.
        let (status, head, _) = http(host, method, path, &[("Accept", "text/html")], "");
        if *method == "GET" {
            assert_eq!(status, 303, "{path}: {head}");
            assert!(head.to_lowercase().contains("location: /login"), "{path}: {head}");
        } else {
            assert_eq!(status, 401, "{method} {path}: {head}");
        }
        // A token in the URL is not a token.
        let (status, _, _) = http(host, method, &format!("{path}?token={TOKEN}"), &[], "");
        assert_eq!(status, 401, "{method} {path}?token=");
    }
    // With the token as a bearer header, a script reads the pages.
    let bearer = format!("Bearer {TOKEN}");
    for path in ["/jobs", "/jobs/1", "/datasets/1", "/policies/1", "/sweeps", "/jobs/1/curves.json"]
    {
        let (status, head, _) = http(host, "GET", path, &[("Authorization", &bearer)], "");
        assert_eq!(status, 200, "{path}: {head}");
    }
    // The login page is open; a wrong token there sets no cookie; the right one an HttpOnly,
    // SameSite=Strict one that then opens the pages.
    assert_eq!(http(host, "GET", "/login", &[], "").0, 200);
    let form = [("Content-Type", "application/x-www-form-urlencoded")];
    let (status, head, _) = http(host, "POST", "/login", &form, "token=nope");
    assert_eq!(status, 401, "{head}");
    assert!(!head.to_lowercase().contains("set-cookie"), "{head}");
    let (status, head, _) = http(host, "POST", "/login", &form, &format!("token={TOKEN}"));
    assert_eq!(status, 303, "{head}");
    let cookie = head
        .lines()
        .find_map(|l| l.strip_prefix("set-cookie: ").or_else(|| l.strip_prefix("Set-Cookie: ")))
        .unwrap_or_else(|| panic!("no cookie set: {head}"));
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"), "{cookie}");
    let pair = cookie.split(';').next().unwrap();
    assert_eq!(http(host, "GET", "/jobs", &[("Cookie", pair)], "").0, 200);
    // A change asked for by another site's page is refused even with the cookie.
    let (status, _, _) = http(
        host,
        "POST",
        "/jobs/1/hold",
        &[("Cookie", pair), ("Origin", "http://evil.example")],
        "",
    );
    assert_eq!(status, 403);
    // A bad observation in the act box names the number.
    let act = json!({ "observation": "0, 1, x" }).to_string();
    let (status, _, body) = http(
        host,
        "POST",
        "/policies/1/act",
        &[("Authorization", &bearer), ("Content-Type", "application/json")],
        &act,
    );
    assert_eq!(status, 400, "{body}");
    assert!(body.contains("observation[2]"), "{body}");
}

/// chromedriver on a free port; killed when dropped.
struct Driver {
    child: Child,
    port: u16,
}

impl Driver {
    fn start() -> Driver {
        let exe = ["/usr/bin/chromedriver", "/usr/lib/chromium/chromedriver"]
            .into_iter()
            .find(|p| std::path::Path::new(p).exists())
            .expect(
                "chromedriver is missing: the dashboard's browser tests need Debian's chromium and \
                 chromium-driver (`make deps` installs them as root: apt-get install chromium \
                 chromium-driver)",
            );
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = Command::new(exe)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawning chromedriver");
        let start = Instant::now();
        while TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(start.elapsed() < Duration::from_secs(30), "chromedriver did not listen");
            std::thread::sleep(Duration::from_millis(50));
        }
        Driver { child, port }
    }

    async fn browser(&self) -> Client {
        let mut caps = serde_json::Map::new();
        caps.insert(
            "goog:chromeOptions".into(),
            json!({ "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1000", "--autoplay-policy=no-user-gesture-required"] }),
        );
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        ClientBuilder::new(connector)
            .capabilities(caps)
            .connect(&format!("http://127.0.0.1:{}", self.port))
            .await
            .expect("a Chromium session")
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits up to `limit` for `check` to give a value; panics naming `what`.
async fn wait_for<T>(what: &str, limit: Duration, mut check: impl AsyncFnMut() -> Option<T>) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = check().await {
            return v;
        }
        assert!(start.elapsed() < limit, "after {limit:?}: {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn text(c: &Client, css: &str) -> Option<String> {
    c.find(Locator::Css(css)).await.ok()?.text().await.ok()
}

async fn script(c: &Client, js: &str) -> serde_json::Value {
    c.execute(js, vec![]).await.unwrap_or_else(|e| panic!("{js}: {e}"))
}

#[tokio::test]
async fn a_browser_follows_a_job_live_plays_its_video_and_cancels_it() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--token", TOKEN]);
    let mut c = Clients::new(server.channel().await, Some(TOKEN));
    let d = c.dataset("d", vec![trajectory(60, 0), trajectory(60, 1)]).await;
    // Long enough to watch; reports every 20 updates.
    let settings = pb::TrainSettings { report_every: Some(20), ..quick_settings(200_000) };
    let job = c.job(d.id, settings).await;
    let ui = Dashboard::start(&server);
    let driver = Driver::start();
    let b = driver.browser().await;

    // Without the token, the browser lands on the login page; with it, on the jobs.
    b.goto(&format!("{}/jobs/{}", ui.url, job.id)).await.unwrap();
    assert!(b.current_url().await.unwrap().path() == "/login");
    b.find(Locator::Id("token")).await.unwrap().send_keys(TOKEN).await.unwrap();
    b.find(Locator::Id("login")).await.unwrap().click().await.unwrap();
    wait_for("the jobs page after logging in", Duration::from_secs(10), async || {
        (b.current_url().await.ok()?.path() == "/jobs").then_some(())
    })
    .await;

    // The running job's step advances on the page without a reload.
    let step_css = format!("#job-{} .steps", job.id);
    let first = wait_for("the job running with a step", Duration::from_secs(60), async || {
        let t = text(&b, &step_css).await?;
        (!t.starts_with("0/")).then_some(t)
    })
    .await;
    script(&b, "window.__sameDocument = true; return null;").await;
    let later = wait_for("the step to advance", Duration::from_secs(30), async || {
        let t = text(&b, &step_css).await?;
        (t != first).then_some(t)
    })
    .await;
    assert_eq!(
        script(&b, "return window.__sameDocument === true;").await,
        json!(true),
        "the page reloaded"
    );
    eprintln!("jobs page: {first} then {later}");

    // Its curves gain points as it trains.
    b.goto(&format!("{}/jobs/{}", ui.url, job.id)).await.unwrap();
    let points = async || -> Option<u64> {
        let v = script(&b, "const e = document.querySelector('#charts'); return e && e.dataset.points ? Number(e.dataset.points) : null;").await;
        v.as_u64()
    };
    let before = wait_for("the curves drawn", Duration::from_secs(30), points).await;
    script(&b, "window.__sameDocument = true; return null;").await;
    let after = wait_for("the curves to gain points", Duration::from_secs(30), async || {
        points().await.filter(|p| *p > before)
    })
    .await;
    assert_eq!(script(&b, "return window.__sameDocument === true;").await, json!(true));
    eprintln!("job page: {before} then {after} progress points");

    // A cancel from the page of running jobs ends the job, as the store says, and the row
    // leaves that page by itself once the job is no longer running.
    b.goto(&format!("{}/jobs?state=running", ui.url)).await.unwrap();
    let cancel = format!("#job-{} button[data-action=cancel]", job.id);
    b.wait().for_element(Locator::Css(&cancel)).await.unwrap().click().await.unwrap();
    let events = c.watch_to_end(job.id, 0).await;
    let Some(pb::job_event::Body::Finished(f)) = &events.last().unwrap().body else {
        panic!("no end")
    };
    assert_eq!(f.state, i32::from(pb::JobState::Cancelled));
    let db = sqlx::SqlitePool::connect(&format!(
        "sqlite://{}?mode=ro",
        dir.path().join("ciql.db").display()
    ))
    .await
    .expect("opening the store");
    let (state, requested): (String, i64) =
        sqlx::query_as("SELECT state, cancel_requested FROM jobs WHERE id = ?")
            .bind(job.id)
            .fetch_one(&db)
            .await
            .unwrap();
    assert_eq!((state.as_str(), requested), ("cancelled", 1));
    let row = format!("#job-{}", job.id);
    wait_for(
        "the cancelled job to leave the running jobs' page",
        Duration::from_secs(10),
        async || b.find(Locator::Css(&row)).await.is_err().then_some(()),
    )
    .await;
    b.goto(&format!("{}/jobs", ui.url)).await.unwrap();
    wait_for("the row to say cancelled", Duration::from_secs(10), async || {
        (text(&b, &format!("#job-{} .state", job.id)).await? == "cancelled").then_some(())
    })
    .await;

    // The cancelled job's last checkpoint is a policy: its page renders a rollout that plays.
    assert!(f.policy_id > 0);
    b.goto(&format!("{}/jobs/{}", ui.url, job.id)).await.unwrap();
    b.find(Locator::Id("rollout-horizon")).await.unwrap().clear().await.unwrap();
    b.find(Locator::Id("rollout-horizon")).await.unwrap().send_keys("40").await.unwrap();
    b.find(Locator::Id("render")).await.unwrap().click().await.unwrap();
    let start = Instant::now();
    let duration = loop {
        let v = script(&b, "const v = document.querySelector('#rollout'); return v.duration > 0 ? v.duration : null;").await;
        if let Some(d) = v.as_f64() {
            break d;
        }
        let failed = script(&b, "return document.querySelector('#rollout').error !== null;").await;
        if failed == json!(true) || start.elapsed() > Duration::from_secs(120) {
            // The status line carries ciqld's answer once the page has asked for it.
            tokio::time::sleep(Duration::from_secs(1)).await;
            let state = script(&b, "const v = document.querySelector('#rollout'); return [v.src, v.networkState, v.readyState, v.error && v.error.code, v.error && v.error.message, document.querySelector('#render-status').textContent];").await;
            panic!(
                "the rollout video did not load: [src, networkState, readyState, error, message, status] {state}"
            );
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert!(duration > 0.5, "a 40-action episode at 20 Hz plays {duration} s");
    wait_for("the video to play", Duration::from_secs(20), async || {
        let v = script(
            &b,
            "const v = document.querySelector('#rollout'); v.play(); return v.currentTime;",
        )
        .await;
        v.as_f64().filter(|t| *t > 0.0)
    })
    .await;

    // Logged out (the cookie gone), the browser is back at the login page.
    b.goto(&format!("{}/logout", ui.url)).await.unwrap();
    b.goto(&format!("{}/policies", ui.url)).await.unwrap();
    assert_eq!(b.current_url().await.unwrap().path(), "/login");
    b.close().await.unwrap();
}

#[tokio::test]
async fn a_queued_job_and_its_sweep_have_pages_and_strangers_hosts_and_dropped_sockets_are_survived()
 {
    let dir = tempfile::tempdir().unwrap();
    // Nothing runs: the jobs stay queued with no event at all.
    let server = Server::start(dir.path(), &["--max-concurrent-jobs", "0"]);
    let mut c = Clients::new(server.channel().await, None);
    let d = c.dataset("d", vec![trajectory(30, 0)]).await;
    let mut sweeps = pb::sweeps_client::SweepsClient::new(server.channel().await);
    let sweep = sweeps
        .create(pb::CreateSweepRequest {
            name: "queued".into(),
            algorithms: vec!["ciql-a".into()],
            dataset_ids: vec![d.id],
            seeds: vec![0, 1],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let job = sweep.jobs[0].job_id;
    let ui = Dashboard::start(&server);
    let host = ui.host().to_owned();
    for path in [
        format!("/jobs/{job}"),
        format!("/jobs/{job}/curves.json"),
        format!("/sweeps/{}", sweep.id),
        format!("/sweeps/{}/curves.json", sweep.id),
    ] {
        let h = host.clone();
        let started = Instant::now();
        let (status, head, body) =
            tokio::task::spawn_blocking(move || http(&h, "GET", &path, &[], "")).await.unwrap();
        assert_eq!(status, 200, "{head}\n{body}");
        assert!(started.elapsed() < Duration::from_secs(5), "{:?}", started.elapsed());
    }
    // A page of another site whose DNS name now points here sends its own name as Host.
    let evil = [("Host", "evil.example:8080"), ("Origin", "http://evil.example:8080")];
    let raw = |method: &str, path: &str| {
        let mut s = TcpStream::connect(&host).unwrap();
        let mut req =
            format!("{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: 0\r\n");
        for (k, v) in evil {
            req.push_str(&format!("{k}: {v}\r\n"));
        }
        req.push_str("\r\n");
        s.write_all(req.as_bytes()).unwrap();
        let mut answer = String::new();
        s.read_to_string(&mut answer).unwrap();
        answer
    };
    for (method, path) in
        [("GET", "/jobs"), ("POST", &*format!("/jobs/{job}/cancel")), ("POST", "/login")]
    {
        let answer = raw(method, path);
        assert!(answer.starts_with("HTTP/1.1 421"), "{method} {path}: {answer}");
        assert!(answer.contains("--public-host"), "{answer}");
    }
    // Browsers that go away mid-answer (a closed tab, an aborted range request) cost their
    // connection only.
    for _ in 0..20 {
        // Ten answers asked for at once and none read: the later writes meet a closed peer.
        let mut s = TcpStream::connect(&host).unwrap();
        let one = format!("GET /assets/uPlot.iife.min.js HTTP/1.1\r\nHost: {host}\r\n\r\n");
        s.write_all(one.repeat(10).as_bytes()).unwrap();
        drop(s);
    }
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(http(&host, "GET", "/jobs", &[], "").0, 200, "the dashboard is still up");
    let mut ui = ui;
    assert!(ui.child.try_wait().unwrap().is_none(), "ciql ui exited");
}
