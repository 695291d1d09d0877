//! `cluster-bench`: the wall time of one sweep of short jobs on 1, 2, ... workers sharing a
//! real PostgreSQL server and an artifact store (a folder, or with `--store bucket` a bucket
//! of a real S3-compatible server, each worker with its own local copy), beside one `ciqld
//! serve --max-concurrent-jobs 0`: a benchmark that prints figures, not a test.
//!
//! ```sh
//! cargo build --release --bins && target/release/cluster-bench --jobs 8 --workers 1,3 --updates 1500
//! ```
//!
//! Each worker trains one job at a time with the threads its share of the machine's cores
//! gives it (`--threads`, default: cores / workers, at least 1), so on one machine the
//! speed-up is bounded by its cores; workers on machines of their own are what it is for.
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::grpc::{Clients, trajectory};
use ciql_tests::postgres::{Cluster, Worker};

struct Args {
    jobs: u32,
    workers: Vec<usize>,
    updates: u64,
    threads: Option<usize>,
    bucket: bool,
}

fn parse() -> Args {
    let mut args =
        Args { jobs: 8, workers: vec![1, 3], updates: 1500, threads: None, bucket: false };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--jobs" => args.jobs = value().parse().expect("--jobs N"),
            "--updates" => args.updates = value().parse().expect("--updates N"),
            "--threads" => args.threads = Some(value().parse().expect("--threads N")),
            "--store" => {
                args.bucket = match value().as_str() {
                    "folder" => false,
                    "bucket" => true,
                    other => panic!("--store folder|bucket, not {other}"),
                }
            }
            "--workers" => {
                args.workers =
                    value().split(',').map(|w| w.parse().expect("--workers 1,3")).collect()
            }
            "-h" | "--help" => {
                println!(
                    "cluster-bench [--jobs 8] [--workers 1,3] [--updates 1500] [--threads T] [--store folder|bucket]"
                );
                std::process::exit(0);
            }
            other => panic!("unknown flag {other} (see --help)"),
        }
    }
    args
}

/// One sweep of `jobs` jobs on `workers` workers: its wall time, from the sweep's creation
/// to its last job's success.
async fn run(args: &Args, workers: usize) -> Duration {
    let cluster = if args.bucket { Cluster::start_with_bucket() } else { Cluster::start() };
    let mut c = Clients::new(cluster.server.channel().await, None);
    let d = c
        .upload_trajectories("d", "iiwa-lift-v1", vec![trajectory(60, 0), trajectory(70, 1)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    // On one machine shared by all workers, each job gets its share of the cores.
    let threads = args.threads.unwrap_or((cores / workers).max(1));
    let running: Vec<Worker> = (0..workers)
        .map(|i| {
            cluster.worker(
                &format!("bench-{i}"),
                &["--max-concurrent-jobs", "1", "--job-threads", &threads.to_string()],
            )
        })
        .collect();
    let seeds: Vec<String> = (0..args.jobs).map(|s| s.to_string()).collect();
    let started = Instant::now();
    let out = cluster.server.ciql(&[
        "sweep",
        "create",
        "--name",
        "bench",
        "--algorithms",
        "ciql-a",
        "--datasets",
        &d.id.to_string(),
        "--seeds",
        &seeds.join(","),
        "--updates",
        &args.updates.to_string(),
        "--batch",
        "64",
        "--hidden",
        "128,128",
        "--screen-every",
        "0",
        "--test-episodes",
        "0",
        "--warmup",
        "500",
        "--checkpoint-every",
        &args.updates.to_string(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    loop {
        let jobs = c.jobs.list(pb::ListJobsRequest::default()).await.unwrap().into_inner().jobs;
        let failed: Vec<_> =
            jobs.iter().filter(|j| j.state() == pb::JobState::Failed).map(|j| &j.message).collect();
        assert!(failed.is_empty(), "{failed:?}");
        if jobs.len() == args.jobs as usize
            && jobs.iter().all(|j| j.state() == pb::JobState::Succeeded)
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let wall = started.elapsed();
    eprintln!(
        "{workers} worker(s), {threads} thread(s) each by share: {:.1} s",
        wall.as_secs_f64()
    );
    drop(running);
    wall
}

#[tokio::main]
async fn main() {
    let args = parse();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut walls = Vec::new();
    for &w in &args.workers {
        walls.push((w, run(&args, w).await));
    }
    let base = walls[0].1.as_secs_f64();
    for (w, wall) in &walls {
        println!(
            "{{\"jobs\": {}, \"updates\": {}, \"store\": \"{}\", \"workers\": {w}, \"cores\": {cores}, \"wall_s\": {:.1}, \"speedup_vs_{}\": {:.2}}}",
            args.jobs,
            args.updates,
            if args.bucket { "bucket" } else { "folder" },
            wall.as_secs_f64(),
            walls[0].0,
            base / wall.as_secs_f64()
        );
    }
}
