//! Past one machine: one `ciqld serve --max-concurrent-jobs 0` and several `ciqld worker`
//! processes on a real PostgreSQL server and a shared artifact folder. Jobs spread over the
//! workers, a worker killed mid-job hands its job to another once its lease runs out (the job
//! resumes from its saved run, its events numbered without a gap), Watch on the API process
//! follows events the workers store (LISTEN/NOTIFY), and no job is ever run by two workers
//! at once.
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::eventually;
use ciql_tests::grpc::{Clients, quick_settings, trajectory};
use ciql_tests::postgres::{Cluster, Worker};
use pb::job_event::Body;

/// Leases short enough for a test: a dead worker's job moves after about 3 s.
const LEASE: [&str; 4] = ["--lease-seconds", "3", "--heartbeat-seconds", "0.5"];

/// A worker with 3-second leases training `jobs` jobs at once.
fn worker(cluster: &Cluster, name: &str, jobs: usize) -> Worker {
    let jobs = jobs.to_string();
    let mut flags = vec!["--max-concurrent-jobs", jobs.as_str()];
    flags.extend_from_slice(&LEASE);
    cluster.worker(name, &flags)
}

async fn create(c: &mut Clients, dataset: i64, settings: pb::TrainSettings, n: u32) -> Vec<i64> {
    let mut ids = Vec::new();
    for seed in 0..n {
        let jobs = c
            .jobs
            .create(pb::CreateJobRequest {
                algorithm: "ciql-a".into(),
                dataset_ids: vec![dataset],
                settings: Some(settings.clone()),
                seeds: vec![u64::from(seed)],
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner()
            .jobs;
        ids.extend(jobs.iter().map(|j| j.id));
    }
    ids
}

/// The cluster, a client of its API process, and a dataset of two short trajectories there.
async fn with_dataset(cluster: Cluster) -> (Cluster, Clients, i64) {
    let mut c = Clients::new(cluster.server.channel().await, None);
    let d = c
        .upload_trajectories("d", "iiwa-lift-v1", vec![trajectory(40, 0), trajectory(50, 1)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    (cluster, c, d.id)
}

/// 2500 updates, the run saved every 200.
fn saving_every_200() -> pb::TrainSettings {
    pb::TrainSettings { checkpoint_every: Some(200), ..quick_settings(2500) }
}

async fn job(c: &mut Clients, id: i64) -> pb::Job {
    c.jobs.get(pb::GetJobRequest { id }).await.unwrap().into_inner()
}

/// Every event of a finished job is numbered 1, 2, 3, ...; its attempts are its Started
/// events, numbered 1, 2, ...; within each attempt the progress only moves forward, and an
/// attempt resumes no later than where the one before it had come: two workers never wrote
/// for the job at once. Returns the workers of its attempts in order.
fn check_one_worker_at_a_time(id: i64, events: &[pb::JobEvent], attempts: u32) -> Vec<String> {
    let seqs: Vec<i64> = events.iter().map(|e| e.seq).collect();
    assert_eq!(seqs, (1..=seqs.len() as i64).collect::<Vec<_>>(), "job {id}: gap-free events");
    let mut workers = Vec::new();
    let mut last_step = 0u64;
    for e in events {
        match &e.body {
            Some(Body::Started(s)) => {
                assert_eq!(s.attempt as usize, workers.len() + 1, "job {id}: attempts in order");
                assert!(
                    s.resumed_from_step <= last_step,
                    "job {id}: attempt {} resumed from {} past the {last_step} reached",
                    s.attempt,
                    s.resumed_from_step
                );
                assert!(!s.worker.is_empty(), "job {id}: a start names its worker");
                workers.push(s.worker.clone());
                last_step = s.resumed_from_step;
            }
            Some(Body::Progress(p)) => {
                assert!(
                    p.step > last_step,
                    "job {id}: progress went back ({} after {last_step}): two writers",
                    p.step
                );
                last_step = p.step;
            }
            _ => {}
        }
    }
    assert_eq!(workers.len(), attempts as usize, "job {id}: one Started per attempt");
    match events.last().and_then(|e| e.body.as_ref()) {
        Some(Body::Finished(f)) => {
            assert_eq!(f.state(), pb::JobState::Succeeded, "job {id}: {}", f.message)
        }
        other => panic!("job {id} did not end with Finished: {other:?}"),
    }
    workers
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_run_two_jobs_at_once_and_a_killed_workers_job_finishes_on_the_other() {
    let (cluster, mut c, d) = with_dataset(Cluster::start()).await;
    let ids = create(&mut c, d, saving_every_200(), 2).await;
    // Nothing trains in the API process.
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert_eq!(job(&mut c, ids[0]).await.state(), pb::JobState::Queued);

    let mut a = worker(&cluster, "worker-a", 1);
    let deadline = Instant::now() + Duration::from_secs(120);
    while job(&mut c, ids[0]).await.state() != pb::JobState::Running {
        assert!(Instant::now() < deadline, "worker-a took no job within 120 s");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Room for the other job and the one it takes over.
    let _b = worker(&cluster, "worker-b", 2);
    let running = loop {
        let jobs = [job(&mut c, ids[0]).await, job(&mut c, ids[1]).await];
        if jobs.iter().all(|j| j.state() == pb::JobState::Running) {
            break jobs;
        }
        assert!(Instant::now() < deadline, "both jobs running within 120 s: {jobs:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let mut workers: Vec<&str> = running.iter().map(|j| j.worker.as_str()).collect();
    workers.sort();
    assert_eq!(workers, ["worker-a", "worker-b"], "two jobs run on different workers at once");
    let victim = running.iter().find(|j| j.worker == "worker-a").unwrap().id;

    // Watched through the API process, which trains nothing: these are the workers' events,
    // relayed by the database's notifications. Once worker-a has saved the run, kill it.
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id: victim, after_seq: 0 }).await.unwrap().into_inner();
    let mut seen = Vec::new();
    loop {
        let event = stream.message().await.unwrap().expect("the job ended before a save");
        let saved = matches!(&event.body, Some(Body::Checkpoint(k)) if k.kind == "resume");
        seen.push(event);
        if saved {
            break;
        }
    }
    a.signal(libc::SIGKILL);
    let killed = Instant::now();
    a.wait();
    let mut taken_over = None;
    while let Some(event) = stream.message().await.unwrap() {
        if matches!(&event.body, Some(Body::Started(s)) if s.attempt == 2) {
            taken_over.get_or_insert(killed.elapsed());
        }
        seen.push(event);
    }
    let delay = taken_over.expect("the job started again on another worker");
    eprintln!("worker-a killed; its job started again on worker-b after {delay:?}");
    // The lease (3 s) and the takeover's next look at the queue (2 s) bound the wait.
    assert!(delay >= Duration::from_secs(2), "taken over before the lease ran out: {delay:?}");
    assert!(
        delay < Duration::from_secs(15),
        "{delay:?}; worker-b's log:\n{}",
        cluster.log("worker-b")
    );

    let done = job(&mut c, victim).await;
    assert_eq!((done.state(), done.step, done.attempts), (pb::JobState::Succeeded, 2500, 2));
    assert_eq!(done.worker, "worker-b");
    let workers = check_one_worker_at_a_time(victim, &seen[1..], done.attempts);
    assert_eq!(workers, ["worker-a", "worker-b"]);
    // The policy the other worker registered loads from the shared artifacts, in the API
    // process.
    let act = c
        .policies
        .act(pb::ActRequest {
            policy_id: done.policy_id,
            observations: vec![0.1; 50],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(act.actions.len(), 7);
    // A cancel asked of the API process reaches the worker that runs the job (at its next
    // heartbeat): a long job, cancelled once a worker runs it.
    let long = create(&mut c, d, quick_settings(1_000_000), 1).await[0];
    let deadline = Instant::now() + Duration::from_secs(120);
    while job(&mut c, long).await.state() != pb::JobState::Running {
        assert!(Instant::now() < deadline, "the long job did not start");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A hold reaches it the same way: the worker saves the run, the job waits in the queue
    // on hold, and once released a worker resumes it from that save.
    let asked = Instant::now();
    c.jobs.hold(pb::HoldJobRequest { id: long }).await.unwrap();
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id: long, after_seq: 0 }).await.unwrap().into_inner();
    let held_at = loop {
        let event = stream.message().await.unwrap().expect("the long job ended instead of holding");
        if let Some(Body::Held(h)) = event.body {
            break h.step;
        }
    };
    eprintln!("a hold reached the worker's job in {:?}", asked.elapsed());
    assert!(asked.elapsed() < Duration::from_secs(30), "{:?}", asked.elapsed());
    let deadline = Instant::now() + Duration::from_secs(30);
    while job(&mut c, long).await.state() != pb::JobState::Queued {
        assert!(Instant::now() < deadline, "the held job stayed running");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    c.jobs.release(pb::ReleaseJobRequest { id: long }).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while job(&mut c, long).await.state() != pb::JobState::Running {
        assert!(Instant::now() < deadline, "the released job did not start again");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let asked = Instant::now();
    c.jobs.cancel(pb::CancelJobRequest { id: long }).await.unwrap();
    let events = c.watch_to_end(long, 0).await;
    let resumed = events.iter().find_map(|e| match &e.body {
        Some(Body::Started(s)) if s.attempt == 2 => Some(s.resumed_from_step),
        _ => None,
    });
    assert_eq!(resumed, Some(held_at), "released, it resumes from its hold's save");
    let end = match events.last().and_then(|e| e.body.as_ref()) {
        Some(Body::Finished(f)) => f.state(),
        other => panic!("{other:?}"),
    };
    eprintln!("a cancel reached the worker's job in {:?}", asked.elapsed());
    assert_eq!(end, pb::JobState::Cancelled);
    assert!(asked.elapsed() < Duration::from_secs(30), "{:?}", asked.elapsed());
    let other = ids.iter().copied().find(|&id| id != victim).unwrap();
    let deadline = Instant::now() + Duration::from_secs(180);
    while job(&mut c, other).await.state() != pb::JobState::Succeeded {
        assert!(Instant::now() < deadline, "job {other} did not finish");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn twenty_jobs_on_three_workers_are_each_run_by_one_worker_at_a_time() {
    let cluster = Cluster::start();
    let mut c = Clients::new(cluster.server.channel().await, None);
    let d = c
        .upload_trajectories("d", "iiwa-lift-v1", vec![trajectory(30, 0), trajectory(35, 1)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    let settings = pb::TrainSettings {
        checkpoint_every: Some(100),
        warmup_steps: Some(100),
        ..quick_settings(400)
    };
    let ids = create(&mut c, d.id, settings, 20).await;
    let mut workers: BTreeMap<&str, Worker> =
        ["w1", "w2", "w3"].into_iter().map(|n| (n, worker(&cluster, n, 1))).collect();
    // Kill one worker outright once it has run a job for a while, and later another: their
    // jobs go to the others after the lease; the first comes back under its name and takes
    // its own interrupted job back at once.
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut killed = Vec::new();
    loop {
        let jobs = c.jobs.list(pb::ListJobsRequest::default()).await.unwrap().into_inner().jobs;
        let done = jobs.iter().filter(|j| j.state() == pb::JobState::Succeeded).count();
        if done == ids.len() {
            break;
        }
        assert!(
            jobs.iter().all(|j| matches!(
                j.state(),
                pb::JobState::Queued | pb::JobState::Running | pb::JobState::Succeeded
            )),
            "{jobs:?}"
        );
        let busy = |name: &str| {
            jobs.iter()
                .any(|j| j.state() == pb::JobState::Running && j.worker == name && j.step >= 150)
        };
        if killed.is_empty() && done >= 3 && busy("w1") {
            workers.get_mut("w1").unwrap().signal(libc::SIGKILL);
            workers.get_mut("w1").unwrap().wait();
            killed.push("w1");
        } else if killed.len() == 1 && done >= 8 && busy("w2") {
            workers.get_mut("w2").unwrap().signal(libc::SIGKILL);
            workers.get_mut("w2").unwrap().wait();
            killed.push("w2");
            workers.insert("w1", worker(&cluster, "w1", 1));
        }
        assert!(Instant::now() < deadline, "20 jobs on 3 workers within 600 s ({done} done)");
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    assert_eq!(killed, ["w1", "w2"], "both kills happened");
    let mut attempts_total = 0;
    let mut by_worker: BTreeMap<String, usize> = BTreeMap::new();
    for &id in &ids {
        let j = job(&mut c, id).await;
        let events = c.watch_to_end(id, 0).await;
        let workers = check_one_worker_at_a_time(id, &events[1..], j.attempts);
        assert_eq!(workers.last().unwrap(), &j.worker);
        attempts_total += j.attempts;
        for w in workers {
            *by_worker.entry(w).or_default() += 1;
        }
    }
    eprintln!("20 jobs, {attempts_total} attempts: {by_worker:?}");
    assert!(attempts_total >= 22, "the two killed workers' jobs ran again: {attempts_total}");
    assert!(by_worker.len() == 3, "every worker ran jobs: {by_worker:?}");
}

/// With the artifacts in a bucket of a real S3-compatible server, the workers and the API
/// process share nothing but the database and the bucket (each trains in and loads from its
/// own local copy): a killed worker's job resumes on another from the run it published, the
/// policy serves from the API process through the bucket, and an object changed in the
/// bucket is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_that_share_only_a_bucket_resume_each_others_jobs_and_serve_their_policies() {
    use ciql_tests::postgres::{BUCKET, PREFIX};
    let (cluster, mut c, d) = with_dataset(Cluster::start_with_bucket()).await;
    let s3 = cluster.s3.as_ref().unwrap();
    let id = create(&mut c, d, saving_every_200(), 1).await[0];
    let job_keys = format!("{PREFIX}/jobs/{id}/");

    let mut a = worker(&cluster, "worker-a", 1);
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id, after_seq: 0 }).await.unwrap().into_inner();
    let mut seen = Vec::new();
    let mut saves = 0;
    while saves < 2 {
        let event = stream.message().await.unwrap().expect("the job ended before two saves");
        saves +=
            usize::from(matches!(&event.body, Some(Body::Checkpoint(k)) if k.kind == "resume"));
        seen.push(event);
    }
    // A save's event is stored once the save is in the bucket.
    assert_eq!(s3.keys(BUCKET, &job_keys), [format!("{job_keys}resume.tar")]);
    a.signal(libc::SIGKILL);
    a.wait();
    let _b = worker(&cluster, "worker-b", 1);
    while let Some(event) = stream.message().await.unwrap() {
        seen.push(event);
    }
    let done = job(&mut c, id).await;
    assert_eq!((done.state(), done.step, done.attempts), (pb::JobState::Succeeded, 2500, 2));
    assert_eq!(check_one_worker_at_a_time(id, &seen[1..], 2), ["worker-a", "worker-b"]);
    // worker-b's own folder started empty: it resumed from what worker-a published.
    let resumed = seen.iter().find_map(|e| match &e.body {
        Some(Body::Started(s)) if s.attempt == 2 => Some(s.resumed_from_step),
        _ => None,
    });
    assert!(resumed.is_some_and(|s| s >= 400), "attempt 2 resumed from {resumed:?}");
    assert!(!cluster.local_artifacts("worker-a").join(format!("jobs/{id}/last")).exists());
    // The ended job's run save leaves the bucket (and worker-b's copy); the policy's stay.
    let kept = ["best.tar", "last.tar"].map(|k| format!("{job_keys}{k}"));
    eventually("resume.tar removed from the bucket", || s3.keys(BUCKET, &job_keys) == kept).await;
    assert!(!cluster.local_artifacts("worker-b").join(format!("jobs/{id}/resume")).exists());

    // The API process trained nothing and holds no copy: it loads the policy from the bucket.
    let api_copy = cluster.dir.path().join("api").join("artifacts").join(format!("jobs/{id}"));
    assert!(!api_copy.exists());
    let act = |checkpoint: &str| pb::ActRequest {
        policy_id: done.policy_id,
        checkpoint: checkpoint.into(),
        observations: vec![0.1; 50],
        ..Default::default()
    };
    let best = c.policies.act(act("best")).await.unwrap().into_inner();
    assert_eq!(best.actions.len(), 7);
    assert!(api_copy.join("best").join("manifest.json").exists());
    // An object changed in the bucket does not load.
    std::fs::write(s3.object_file(BUCKET, &format!("{job_keys}last.tar")), b"not the checkpoint")
        .unwrap();
    let err = c.policies.act(act("last")).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition, "{err:?}");
    assert!(err.message().contains("does not match its recorded sha256"), "{}", err.message());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_workers_health_check_follows_its_heartbeat_and_reports_a_stopped_worker() {
    let cluster = Cluster::start();
    // Outside the cluster's folder, which goes with it below.
    let beats = tempfile::tempdir().unwrap();
    let file = beats.path().join("worker-h.health.json");
    let file_arg = file.to_str().unwrap();
    let mut flags = vec!["--health-file", file_arg];
    flags.extend_from_slice(&LEASE);
    let worker = cluster.worker("worker-h", &flags);
    let health =
        || ciql_tests::command("ciqld").args(["health", "--file", file_arg]).output().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let out = health();
        if out.status.success() {
            let line = String::from_utf8_lossy(&out.stdout).into_owned();
            assert!(line.contains("worker worker-h: healthy"), "{line}");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "never healthy: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Stopped past its lease (3 s), it is unhealthy, saying why; resumed, healthy again.
    worker.signal(libc::SIGSTOP);
    tokio::time::sleep(Duration::from_secs(4)).await;
    let out = health();
    assert_eq!(out.status.code(), Some(1));
    let why = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(why.contains("last heartbeat") && why.contains("stopped, hung or gone"), "{why}");
    worker.signal(libc::SIGCONT);
    let deadline = Instant::now() + Duration::from_secs(10);
    while !health().status.success() {
        assert!(Instant::now() < deadline, "not healthy again after SIGCONT");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // A worker whose database is gone beats on, and says it is cut off.
    drop(cluster);
    let deadline = Instant::now() + Duration::from_secs(15);
    let why = loop {
        let out = health();
        if !out.status.success() {
            break String::from_utf8_lossy(&out.stderr).into_owned();
        }
        assert!(Instant::now() < deadline, "still healthy 15 s after its database stopped");
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    assert!(why.contains("the database last answered"), "{why}");
    drop(worker);
}
