//! `ui-bench`: how long each page of the dashboard (`ciql ui`) takes to serve from a store of
//! 1 000 jobs (10 sweeps of 100) and 100 000 events (100 progress events per job): a
//! benchmark that prints figures, not a test.
//!
//! ```sh
//! cargo build --release --bins && target/release/ui-bench --rounds 20
//! ```
//!
//! The jobs are made through ciqld (Sweeps/Create on a `--max-concurrent-jobs 0` server, so
//! none runs); their events and results are then written into its SQLite file as a finished
//! study would have left them, and ciqld is started again over it. Each page is asked for
//! `--rounds` times over a fresh HTTP/1.1 connection after a first request (its time is
//! printed too: it fills what the dashboard keeps, e.g. finished jobs' curves).
use std::io::{Read as _, Write as _};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::grpc::{Clients, trajectory};
use ciql_tests::{Server, command};

const SWEEPS: u64 = 10;
const JOBS_PER_SWEEP: u64 = 100;
const EVENTS_PER_JOB: i64 = 100;

fn get(host: &str, path: &str) -> (u16, usize, Duration) {
    let start = Instant::now();
    let mut s = TcpStream::connect(host).expect("connecting to ciql ui");
    write!(s, "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n").unwrap();
    let mut answer = Vec::new();
    s.read_to_end(&mut answer).unwrap();
    let elapsed = start.elapsed();
    let text = String::from_utf8_lossy(&answer);
    let status = text.split_whitespace().nth(1).and_then(|c| c.parse().ok()).unwrap_or(0);
    (status, answer.len(), elapsed)
}

fn progress_body(step: i64) -> String {
    serde_json::json!({
        "type": "progress", "step": step, "updates": 10_000,
        "losses": {
            "critic_loss": -0.017, "expert_term": -0.457, "value_term": 0.018, "chi2_term": 0.491,
            "noise_term": -0.070, "actor_loss": -5.97, "alpha_ent": 0.001, "critic_grad_norm": 6.48,
            "actor_grad_norm": 0.87, "q_expert": 11.18, "q_agent": -3.98, "reward_expert": 0.457,
            "reward_agent": -0.516, "log_std": -3.48, "bc_term": 0.0, "penalty_term": 0.0,
            "policy_chi2_term": 0.0
        },
        "updates_per_sec": 28.8, "eta_s": 1950.1
    })
    .to_string()
}

#[tokio::main]
async fn main() {
    let mut rounds = 20usize;
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        match flag.as_str() {
            "--rounds" => rounds = args.next().and_then(|v| v.parse().ok()).expect("--rounds N"),
            other => panic!("unknown flag {other}; ui-bench [--rounds N]"),
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(dir.path(), &["--max-concurrent-jobs", "0"]);
    let mut c = Clients::new(server.channel().await, None);
    let d = c.dataset("bench", vec![trajectory(100, 0), trajectory(120, 1)]).await;
    let mut sweeps = pb::sweeps_client::SweepsClient::new(server.channel().await);
    for i in 0..SWEEPS {
        sweeps
            .create(pb::CreateSweepRequest {
                name: format!("bench-{i}"),
                algorithms: vec!["ciql-a".into()],
                dataset_ids: vec![d.id],
                seeds: (0..JOBS_PER_SWEEP).collect(),
                settings: Some(pb::TrainSettings { updates: Some(10_000), ..Default::default() }),
                ..Default::default()
            })
            .await
            .expect("creating a sweep");
    }
    server.signal(libc::SIGTERM);
    server.wait_exit(Duration::from_secs(30));

    let db =
        sqlx::SqlitePool::connect(&format!("sqlite://{}", dir.path().join("ciql.db").display()))
            .await
            .expect("opening the store");
    let mut tx = db.begin().await.unwrap();
    let ids: Vec<(i64,)> = sqlx::query_as("SELECT id FROM jobs").fetch_all(&mut *tx).await.unwrap();
    let tested = r#"{"episodes":200,"grasp_success_rate":0.37,"lift_success_rate":0.285,"mean_episode_length":345.48,"mean_table_touches":4.66}"#;
    for (id,) in &ids {
        for seq in 1..=EVENTS_PER_JOB {
            sqlx::query("INSERT INTO job_events (job_id, seq, body) VALUES (?, ?, ?)")
                .bind(id)
                .bind(seq)
                .bind(progress_body(seq * 100))
                .execute(&mut *tx)
                .await
                .unwrap();
        }
        sqlx::query(
            "UPDATE jobs SET state = 'succeeded', step = updates, attempts = 1, best_tested = ?, \
             best_step = 4600, best_success = 0.37, started_at = created_at, finished_at = created_at, \
             worker = 'bench' WHERE id = ?",
        )
        .bind(tested)
        .bind(id)
        .execute(&mut *tx)
        .await
        .unwrap();
    }
    tx.commit().await.unwrap();
    let (jobs, events): (i64, i64) =
        sqlx::query_as("SELECT (SELECT COUNT(*) FROM jobs), (SELECT COUNT(*) FROM job_events)")
            .fetch_one(&db)
            .await
            .unwrap();
    db.close().await;

    let server = Server::start(dir.path(), &["--max-concurrent-jobs", "0"]);
    let mut ui = command("ciql")
        .args(["--addr", &server.url, "ui", "--listen", "127.0.0.1:0"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("spawning ciql ui");
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(ui.stdout.take().unwrap()), &mut line)
        .unwrap();
    let host = line
        .strip_prefix("ciql ui: listening on http://")
        .and_then(|r| r.split_whitespace().next())
        .expect("ciql ui's address")
        .to_owned();
    let mid = ids[ids.len() / 2].0;
    let pages = [
        "/jobs".to_owned(),
        "/jobs?limit=1000".to_owned(),
        format!("/jobs/{mid}"),
        format!("/jobs/{mid}/curves.json"),
        "/datasets".to_owned(),
        format!("/datasets/{}", d.id),
        format!("/datasets/{}/confidence.json", d.id),
        "/sweeps".to_owned(),
        "/sweeps/5".to_owned(),
        "/sweeps/5/curves.json".to_owned(),
        "/policies".to_owned(),
    ];
    println!(
        "ciql ui over {jobs} jobs and {events} events; {rounds} requests per page after one warm-up"
    );
    println!(
        "{:<28} {:>6} {:>10} {:>9} {:>9} {:>9}",
        "page", "status", "bytes", "first ms", "p50 ms", "max ms"
    );
    let mut worst = Duration::ZERO;
    for page in &pages {
        let host = host.clone();
        let page2 = page.clone();
        let (status, bytes, first, mut times) = tokio::task::spawn_blocking(move || {
            let (status, bytes, first) = get(&host, &page2);
            let times: Vec<Duration> = (0..rounds).map(|_| get(&host, &page2).2).collect();
            (status, bytes, first, times)
        })
        .await
        .unwrap();
        times.sort();
        let (p50, max) = (times[times.len() / 2], *times.last().unwrap());
        worst = worst.max(max).max(first);
        println!(
            "{page:<28} {status:>6} {bytes:>10} {:>9.1} {:>9.1} {:>9.1}",
            first.as_secs_f64() * 1e3,
            p50.as_secs_f64() * 1e3,
            max.as_secs_f64() * 1e3
        );
    }
    println!("slowest request: {:.1} ms", worst.as_secs_f64() * 1e3);
    let _ = ui.kill();
    let _ = ui.wait();
}
