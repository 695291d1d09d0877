//! A hostile but legitimate caller against a real ciqld (port 0, temporary data folder):
//! every defect of the hardening issue, each checked for its status code and field, a
//! server still alive after, nothing stored, and (for the memory cases) the server's peak
//! RSS read from /proc.
use std::path::Path;
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::Server;
use ciql_tests::grpc::{Clients, quick_settings, trajectory};
use ciql_tests::hostile::{alive_with, expect, peak_rss};
use hdf5_pure::FileBuilder;
use pb::job_event::Body;
use tonic::Code;

#[tokio::test]
async fn settings_out_of_range_or_over_the_memory_limit_are_refused_and_the_server_lives() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--max-job-memory", "2000000000"]);
    let mut c = Clients::new(server.channel().await, None);
    let d = c
        .upload_trajectories("d", "iiwa-lift-v1", vec![trajectory(30, 0)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    let job = |settings: pb::TrainSettings| pb::CreateJobRequest {
        algorithm: "ciql-a".into(),
        dataset_ids: vec![d.id],
        settings: Some(settings),
        ..Default::default()
    };
    let q = || quick_settings(10);
    let cases: Vec<(pb::TrainSettings, &str)> = vec![
        (
            pb::TrainSettings { batch: Some(u32::MAX), ..q() },
            "settings.batch: 4294967295 is outside [1, 8192]",
        ),
        (pb::TrainSettings { agent_buffer: Some(1_000_000_000), ..q() }, "settings.agent_buffer"),
        (pb::TrainSettings { hidden: vec![256, 1 << 20], ..q() }, "settings.hidden[1]"),
        (pb::TrainSettings { hidden: vec![16; 9], ..q() }, "settings.hidden"),
        (pb::TrainSettings { updates: Some(u64::MAX), ..q() }, "settings.updates"),
        (pb::TrainSettings { warmup_steps: Some(u64::MAX), ..q() }, "settings.warmup_steps"),
        (pb::TrainSettings { test_horizon: Some(u32::MAX), ..q() }, "settings.test_horizon"),
        (pb::TrainSettings { screen_episodes: Some(u32::MAX), ..q() }, "settings.screen_episodes"),
        (pb::TrainSettings { test_seeds: Some(0), ..q() }, "settings.test_seeds"),
        (pb::TrainSettings { keep_top: Some(1000), ..q() }, "settings.keep_top"),
        (pb::TrainSettings { patience: Some(u64::MAX), ..q() }, "settings.patience"),
        // Patience counts from screenings: without them it is refused, not ignored.
        (
            pb::TrainSettings { patience: Some(1000), screen_every: Some(0), ..q() },
            "settings.patience",
        ),
        (pb::TrainSettings { warmup_policy: "scripted".into(), ..q() }, "settings.warmup_policy"),
        (pb::TrainSettings { ciqle_chi2: "cubed".into(), ..q() }, "settings.ciqle_chi2"),
        (pb::TrainSettings { init: "xavier".into(), ..q() }, "settings.init"),
        (pb::TrainSettings { filter: "soft".into(), ..q() }, "settings.filter"),
        (
            pb::TrainSettings { env_steps_per_update: Some(0), ..q() },
            "settings.env_steps_per_update",
        ),
        (pb::TrainSettings { train_horizon: Some(0), ..q() }, "settings.train_horizon"),
        (pb::TrainSettings { lambda_min: Some(f64::NAN), ..q() }, "settings.lambda_min"),
        (pb::TrainSettings { gamma: Some(1.0), ..q() }, "settings.gamma"),
        (pb::TrainSettings { tau: Some(f64::INFINITY), ..q() }, "settings.tau"),
        (pb::TrainSettings { alpha_ent: Some(0.0), ..q() }, "settings.alpha_ent"),
        (pb::TrainSettings { report_every: Some(0), ..q() }, "settings.report_every"),
    ];
    for (settings, field) in cases {
        expect(c.jobs.create(job(settings)).await, Code::InvalidArgument, field);
    }
    // Inside every bound, but 10 M transitions of buffer would need about 8.6 GB.
    let big = expect(
        c.jobs.create(job(pb::TrainSettings { agent_buffer: Some(10_000_000), ..q() })).await,
        Code::ResourceExhausted,
        "--max-job-memory",
    );
    assert!(big.message().contains("agent_buffer 10000000"), "{big:?}");
    let seeds = pb::CreateJobRequest { seeds: (0..1001).collect(), ..job(q()) };
    expect(c.jobs.create(seeds).await, Code::InvalidArgument, "seeds");
    alive_with(&mut c, 1, 0).await;
}

/// Waits until job `id` of `server` runs and reports progress in this server's attempt.
async fn wait_for_progress(server: &Server, id: i64) {
    let mut c = Clients::new(server.channel().await, None);
    let deadline = Instant::now() + Duration::from_secs(120);
    let attempt = loop {
        let j = c.jobs.get(pb::GetJobRequest { id }).await.unwrap().into_inner();
        if j.state() == pb::JobState::Running {
            break j.attempts;
        }
        assert!(j.state() == pb::JobState::Queued && Instant::now() < deadline, "{j:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id, after_seq: 0 }).await.unwrap().into_inner();
    let mut started = false;
    loop {
        match stream.message().await.unwrap().expect("the job ended").body {
            Some(Body::Started(s)) => started = s.attempt == attempt,
            Some(Body::Progress(_)) if started => return,
            _ => {}
        }
    }
}

#[tokio::test]
async fn a_job_running_each_time_the_server_dies_fails_at_the_limit_instead_of_resuming_forever() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["--max-job-crashes", "2"];
    let mut server = Server::start(dir.path(), &args);
    let mut c = Clients::new(server.channel().await, None);
    let d = c
        .upload_trajectories("d", "iiwa-lift-v1", vec![trajectory(40, 0)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    let settings = pb::TrainSettings { report_every: Some(10), ..quick_settings(1_000_000) };
    let job = c
        .jobs
        .create(pb::CreateJobRequest {
            algorithm: "ciql-a".into(),
            dataset_ids: vec![d.id],
            settings: Some(settings),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .remove(0);
    for crash in 1..=2 {
        wait_for_progress(&server, job.id).await;
        server.signal(libc::SIGKILL);
        server.wait_exit(Duration::from_secs(30));
        server = Server::start(dir.path(), &args);
        let j = Clients::new(server.channel().await, None)
            .jobs
            .get(pb::GetJobRequest { id: job.id })
            .await
            .unwrap()
            .into_inner();
        if crash == 1 {
            assert!(
                matches!(j.state(), pb::JobState::Queued | pb::JobState::Running),
                "one death resumes: {j:?}"
            );
        } else {
            assert_eq!(j.state(), pb::JobState::Failed, "{j:?}");
            assert!(
                j.message.contains("died 2 times") && j.message.contains("--max-job-crashes 2"),
                "{}",
                j.message
            );
        }
    }
    let mut c = Clients::new(server.channel().await, None);
    let events = c.watch_to_end(job.id, 0).await;
    assert!(
        matches!(&events.last().unwrap().body, Some(Body::Finished(f)) if f.state() == pb::JobState::Failed),
        "{events:?}"
    );
    // A clean stop does not count: the server itself is fine.
    alive_with(&mut c, 1, 1).await;
}

#[tokio::test]
async fn a_second_server_on_a_held_data_folder_exits_at_once_naming_the_folder_and_the_holder() {
    let dir = tempfile::tempdir().unwrap();
    let first = Server::start(dir.path(), &[]);
    let started = Instant::now();
    let second = ciql_tests::command("ciqld")
        .args(["serve", "--addr", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    let took = started.elapsed();
    assert!(!second.status.success(), "{second:?}");
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert!(
        stderr.contains(&dir.path().display().to_string())
            && stderr.contains(&format!("pid {}", first.child.id())),
        "{stderr}"
    );
    assert!(second.stdout.is_empty(), "the second server never listened");
    // Not a timing test: a second server that went on to open the database, resume jobs
    // and listen would print its address and keep running; this bounds a hang.
    assert!(took < Duration::from_secs(20), "{took:?}");
    let mut c = Clients::new(first.channel().await, None);
    alive_with(&mut c, 0, 0).await;
}

/// One array of a test file: its name, values, shape, and chunk shape (chunked and
/// gzip-compressed when given).
type Array<'a> = (&'a str, Vec<f64>, Vec<u64>, Option<Vec<u64>>);

/// A robosuite-layout file with one demo whose arrays are given.
fn robosuite_file(path: &Path, arrays: &[Array]) {
    let mut builder = FileBuilder::new();
    let mut data = builder.create_group("data");
    let mut demo = data.create_group("demo_1");
    for (name, values, shape, chunks) in arrays {
        let ds = demo.create_dataset(name);
        ds.with_f64_data(values).with_shape(shape);
        if let Some(chunks) = chunks {
            ds.with_chunks(chunks).with_deflate(6);
        }
    }
    data.add_group(demo.finish());
    builder.add_group(data.finish());
    std::fs::write(path, builder.finish().unwrap()).unwrap();
}

#[tokio::test]
async fn hostile_hdf5_files_are_refused_by_their_declared_shapes_before_they_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(&dir.path().join("data"), &[]);
    let mut c = Clients::new(server.channel().await, None);

    // A million rows declared in every array (860 MB as float64), about 1 MB on the
    // wire (gzip of zeros). Read whole, as ciqld used to, they took the server past 600 MB.
    let rows = 1_000_000u64;
    let huge = dir.path().join("huge.hdf5");
    let zeros = |width: u64| vec![0.0; (rows * width) as usize];
    robosuite_file(
        &huge,
        &[
            ("actions", zeros(7), vec![rows, 7], Some(vec![65536, 7])),
            ("states", zeros(50), vec![rows, 50], Some(vec![16384, 50])),
            ("next_states", zeros(50), vec![rows, 50], Some(vec![16384, 50])),
        ],
    );
    let bytes = std::fs::metadata(&huge).unwrap().len();
    assert!(bytes < 4 << 20, "the hostile file is small: {bytes} bytes");
    expect(
        c.upload_file("huge", "iiwa-lift-v1", &huge).await,
        Code::ResourceExhausted,
        "data/demo_1/actions: 1000000 rows",
    );

    // Wrong ranks and widths name the key.
    let rank = dir.path().join("rank.hdf5");
    robosuite_file(
        &rank,
        &[
            ("actions", vec![0.0; 70], vec![70], None),
            ("states", vec![0.0; 500], vec![10, 50], None),
            ("next_states", vec![0.0; 500], vec![10, 50], None),
        ],
    );
    expect(
        c.upload_file("rank", "iiwa-lift-v1", &rank).await,
        Code::InvalidArgument,
        "data/demo_1/actions: an array of shape [70]",
    );
    let cube = dir.path().join("cube.hdf5");
    robosuite_file(
        &cube,
        &[
            ("actions", vec![0.0; 70], vec![10, 7], None),
            ("states", vec![0.0; 1000], vec![10, 50, 2], None),
            ("next_states", vec![0.0; 500], vec![10, 50], None),
        ],
    );
    expect(
        c.upload_file("cube", "iiwa-lift-v1", &cube).await,
        Code::InvalidArgument,
        "data/demo_1/states",
    );
    let narrow = dir.path().join("narrow.hdf5");
    robosuite_file(
        &narrow,
        &[
            ("actions", vec![0.0; 70], vec![10, 7], None),
            ("states", vec![0.0; 500], vec![10, 50], None),
            ("next_states", vec![0.0; 490], vec![10, 49], None),
        ],
    );
    expect(
        c.upload_file("narrow", "iiwa-lift-v1", &narrow).await,
        Code::InvalidArgument,
        "data/demo_1/next_states: 49 numbers per row, expected 50",
    );
    let short = dir.path().join("short.hdf5");
    robosuite_file(
        &short,
        &[
            ("actions", vec![0.0; 70], vec![10, 7], None),
            ("states", vec![0.0; 500], vec![10, 50], None),
            ("next_states", vec![0.0; 500], vec![10, 50], None),
            ("rewards", vec![0.0; 9], vec![9], None),
        ],
    );
    expect(
        c.upload_file("short", "iiwa-lift-v1", &short).await,
        Code::InvalidArgument,
        "data/demo_1/rewards: 9 rows",
    );

    // robomimic: next_obs narrower than obs (this panicked the reader).
    let robomimic = dir.path().join("robomimic.hdf5");
    {
        let mut builder = FileBuilder::new();
        let mut data = builder.create_group("data");
        let mut demo = data.create_group("demo_1");
        demo.create_dataset("actions").with_f64_data(&[0.0; 14]).with_shape(&[2, 7]);
        for (group, object) in [("obs", 10u64), ("next_obs", 4)] {
            let mut g = demo.create_group(group);
            g.create_dataset("object")
                .with_f64_data(&vec![0.0; 2 * object as usize])
                .with_shape(&[2, object]);
            for (key, width) in [
                ("robot0_joint_pos_cos", 7u64),
                ("robot0_joint_pos_sin", 7),
                ("robot0_joint_vel", 7),
                ("robot0_eef_pos", 3),
                ("robot0_eef_quat", 4),
                ("robot0_gripper_qpos", 6),
                ("robot0_gripper_qvel", 6),
            ] {
                g.create_dataset(key)
                    .with_f64_data(&vec![0.0; 2 * width as usize])
                    .with_shape(&[2, width]);
            }
            demo.add_group(g.finish());
        }
        data.add_group(demo.finish());
        builder.add_group(data.finish());
        std::fs::write(&robomimic, builder.finish().unwrap()).unwrap();
    }
    expect(
        c.upload_file("robomimic", "iiwa-lift-v1", &robomimic).await,
        Code::InvalidArgument,
        "data/demo_1/next_obs/object: 4 numbers per row, expected 10",
    );

    alive_with(&mut c, 0, 0).await;
    let peak = peak_rss(&server);
    println!("ciqld peak RSS after the hostile files: {} MB", peak >> 20);
    assert!(peak < 600 << 20, "peak RSS {} MB", peak >> 20);
}

#[tokio::test]
async fn uploads_share_one_in_flight_budget() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--max-inflight-upload-bytes", "100000"]);
    let mut c = Clients::new(server.channel().await, None);
    // An upload that sends 90 kB and then waits, holding its share.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(ciql_tests::grpc::header("slow", "iiwa-lift-v1", pb::DatasetFormat::Hdf5))
        .await
        .unwrap();
    tx.send(pb::UploadRequest { item: Some(pb::upload_request::Item::Chunk(vec![0; 90_000])) })
        .await
        .unwrap();
    let mut slow_client = c.datasets.clone();
    let slow = tokio::spawn(async move {
        slow_client.upload(tokio_stream::wrappers::ReceiverStream::new(rx)).await
    });
    // The chunk is in the server's spool once its share is held.
    let spooled = || {
        std::fs::read_dir(dir.path().join("tmp"))
            .into_iter()
            .flatten()
            .flatten()
            .any(|e| e.metadata().is_ok_and(|m| m.len() == 90_000))
    };
    let deadline = Instant::now() + Duration::from_secs(30);
    while !spooled() {
        assert!(Instant::now() < deadline, "the slow upload's chunk never reached the spool");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let refused = expect(
        c.upload_trajectories("second", "iiwa-lift-v1", vec![trajectory(20, 1)]).await,
        Code::ResourceExhausted,
        "upload budget",
    );
    assert!(refused.message().contains("--max-inflight-upload-bytes"), "{refused:?}");
    drop(tx);
    let slow = slow.await.unwrap();
    assert_eq!(slow.unwrap_err().code(), Code::InvalidArgument, "90 kB of zeros is no HDF5 file");
    // The budget came back with the call.
    c.upload_trajectories("second", "iiwa-lift-v1", vec![trajectory(20, 1)]).await.unwrap();
}

#[tokio::test]
async fn combine_refuses_duplicates_and_results_over_the_transition_limit() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--max-dataset-transitions", "50"]);
    let mut c = Clients::new(server.channel().await, None);
    let a = c
        .upload_trajectories("a", "iiwa-lift-v1", vec![trajectory(30, 0)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    let b = c
        .upload_trajectories("b", "iiwa-lift-v1", vec![trajectory(30, 1)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    let combine = |ids: Vec<i64>| pb::CombineRequest {
        name: "mix".into(),
        dataset_ids: ids,
        ..Default::default()
    };
    expect(
        c.datasets.combine(combine(vec![a.id; 10_000])).await,
        Code::InvalidArgument,
        "dataset_ids",
    );
    expect(
        c.datasets.combine(combine(vec![a.id, b.id, a.id])).await,
        Code::InvalidArgument,
        "dataset_ids[2]",
    );
    expect(
        c.datasets.combine(combine(vec![a.id, b.id])).await,
        Code::ResourceExhausted,
        "60 transitions",
    );
    expect(
        c.upload_trajectories("c", "iiwa-lift-v1", vec![trajectory(30, 2), trajectory(30, 3)])
            .await,
        Code::ResourceExhausted,
        "--max-dataset-transitions",
    );
    alive_with(&mut c, 2, 0).await;
}

#[tokio::test]
async fn acting_evaluating_and_generating_stay_in_bounds_and_stop_with_their_caller() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let (_, _, policy) = c.trained_policy().await;

    // Huge finite observations: refused by their bound; large ones inside it act in [-1, 1].
    let act = |observations: Vec<f32>| pb::ActRequest {
        policy_id: policy,
        observations,
        ..Default::default()
    };
    let mut huge = vec![0.1f32; 50];
    huge[7] = 3.0e38;
    expect(
        c.policies.act(act(huge)).await,
        Code::InvalidArgument,
        "observations[7]: 300000000000000000000000000000000000000 is outside [-1000000, 1000000]",
    );
    let large: Vec<f32> = (0..100).map(|i| if i % 2 == 0 { 1.0e6 } else { -1.0e6 }).collect();
    let actions = c.policies.act(act(large)).await.unwrap().into_inner().actions;
    assert!(actions.iter().all(|a| a.is_finite() && (-1.0..=1.0).contains(a)), "{actions:?}");

    // Evaluate: bounds, then a long evaluation abandoned by its caller's deadline.
    let eval = |episodes: u32, horizon: u32, seed: Option<u64>| pb::EvaluateRequest {
        policy_id: policy,
        checkpoint: String::new(),
        episodes,
        seed,
        horizon,
    };
    expect(c.policies.evaluate(eval(1, u32::MAX, None)).await, Code::InvalidArgument, "horizon");
    expect(c.policies.evaluate(eval(1001, 10, None)).await, Code::InvalidArgument, "episodes");
    expect(
        c.policies.evaluate(eval(2, 10, Some(u64::MAX - 1))).await,
        Code::InvalidArgument,
        "seed",
    );
    expect(
        c.datasets
            .generate(pb::GenerateRequest {
                name: "g".into(),
                quality: "better".into(),
                count: 2,
                seed: u64::MAX - 5,
                ..Default::default()
            })
            .await,
        Code::InvalidArgument,
        "seed",
    );
    let mut long = tonic::Request::new(eval(1000, 10_000, None));
    long.set_timeout(Duration::from_millis(1500));
    let status =
        c.policies.evaluate(long).await.expect_err("a million steps take longer than 1.5 s");
    assert!(matches!(status.code(), Code::DeadlineExceeded | Code::Cancelled), "{status:?}");
    alive_with(&mut c, 1, 1).await;
    // Abandoned, it stops: the server's CPU time stands still (an evaluation left running
    // would take a core for many minutes).
    let busy = || {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", server.child.id())).unwrap();
        let fields: Vec<&str> = stat.rsplit_once(')').unwrap().1.split_whitespace().collect();
        fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap()
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let before = busy();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let ticks = busy() - before;
    assert!(ticks < 100, "the server used {ticks} clock ticks of CPU in 2 s after the caller left");

    // Render: bounds, then the render slots: two long recordings hold both, a third is
    // refused, and once their callers leave the slots are free again and the CPU is idle.
    let render = |episodes: u32, horizon: u32, cameras: &[&str]| pb::RenderPolicyRequest {
        policy_id: policy,
        episodes,
        horizon,
        video: Some(pb::VideoOptions { cameras: cameras.iter().map(|c| c.to_string()).collect() }),
        ..Default::default()
    };
    expect(c.policies.render(render(21, 10, &[])).await, Code::InvalidArgument, "episodes");
    expect(c.policies.render(render(1, 1001, &[])).await, Code::InvalidArgument, "horizon");
    expect(
        c.policies.render(render(1, 10, &["frontview", "fisheye"])).await,
        Code::InvalidArgument,
        "video.cameras[1]: unknown camera \"fisheye\"",
    );
    let first = c.policies.render(render(20, 1000, &[])).await.unwrap();
    let second = c.policies.render(render(20, 1000, &[])).await.unwrap();
    let third = c.policies.render(render(1, 10, &[])).await;
    expect(third, Code::ResourceExhausted, "videos are being recorded");
    drop((first, second));
    // Their threads see the callers gone at their next frame (or once set up) and give the
    // slots back: within seconds a new recording is taken, and it runs to its end.
    let waited = Instant::now();
    let mut short = loop {
        match c.policies.render(render(1, 5, &[])).await {
            Ok(stream) => break stream.into_inner(),
            Err(s) if s.code() == Code::ResourceExhausted && waited.elapsed().as_secs() < 30 => {
                tokio::time::sleep(Duration::from_millis(200)).await
            }
            Err(s) => panic!("the render slots were not given back: {s:?}"),
        }
    };
    let mut frames = None;
    while let Some(chunk) = short.message().await.unwrap() {
        frames = chunk.summary.map(|s| s.frames).or(frames);
    }
    assert_eq!(frames, Some(5));
    // And nothing keeps rendering: the server's CPU time stands still.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let before = busy();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let ticks = busy() - before;
    assert!(ticks < 100, "abandoned recordings used {ticks} clock ticks of CPU in 2 s");
    alive_with(&mut c, 1, 1).await;

    // The abandoned evaluation does not keep the server from stopping: it would run for
    // many minutes; shutdown waits at most its grace period for calls.
    drop(c);
    let stopping = Instant::now();
    server.signal(libc::SIGTERM);
    let status = server.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "{status:?}");
    println!("ciqld stopped {:?} after SIGTERM", stopping.elapsed());
}

/// A mount made by this test (it runs as root, as CI does), unmounted when dropped: a tmpfs
/// to fill, or a read-only view of a folder bound over itself.
struct Mount(std::path::PathBuf);

fn mount(args: &[&str], dir: &Path) {
    let out =
        std::process::Command::new("mount").args(args).arg(dir).output().expect("running mount");
    assert!(
        out.status.success(),
        "mount {args:?} needs root (as CI runs): {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Mount {
    fn tmpfs(dir: &Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let options = format!("size={size}");
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &options, "tmpfs"])
            .arg(dir)
            .output()
            .expect("running mount");
        assert!(
            out.status.success(),
            "mounting a tmpfs needs root (as CI runs): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self(dir.to_owned())
    }

    /// `dir` read-only from now on, for every process (files open in it stay writable).
    fn read_only(dir: &Path) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let src = dir.to_owned();
        let out = std::process::Command::new("mount")
            .arg("--bind")
            .arg(&src)
            .arg(dir)
            .output()
            .expect("running mount");
        assert!(
            out.status.success(),
            "a bind mount needs root (as CI runs): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        mount(&["-o", "remount,ro,bind"], dir);
        Self(dir.to_owned())
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Fills the file system of `dir` but for about `leave` bytes; returns the filler's path.
fn fill(dir: &Path, leave: u64) -> std::path::PathBuf {
    use std::io::Write as _;
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let block = vec![0u8; 64 << 10];
    let mut written = 0u64;
    while f.write_all(&block).is_ok() {
        written += block.len() as u64;
    }
    drop(f);
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(written.saturating_sub(leave))
        .unwrap();
    path
}

#[tokio::test]
async fn a_full_or_read_only_disk_refuses_uploads_with_a_message_to_act_on_and_stores_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let disk = Mount::tmpfs(&dir.path().join("data"), "8m");
    let server = Server::start(&disk.0, &[]);
    let mut c = Clients::new(server.channel().await, None);
    c.upload_trajectories("kept", "iiwa-lift-v1", vec![trajectory(20, 0)]).await.unwrap();
    let junk = dir.path().join("junk.hdf5");
    std::fs::write(&junk, vec![7u8; 2 << 20]).unwrap();

    let filler = fill(&disk.0, 512 << 10);
    let full = expect(
        c.upload_file("big", "iiwa-lift-v1", &junk).await,
        Code::ResourceExhausted,
        "disk is full",
    );
    assert!(!full.message().contains("/tmp"), "no server paths: {full:?}");
    alive_with(&mut c, 1, 0).await;
    std::fs::remove_file(filler).unwrap();
    // With space again, the same upload gets as far as its contents.
    expect(c.upload_file("big", "iiwa-lift-v1", &junk).await, Code::InvalidArgument, "chunk");

    let spools = Mount::read_only(&disk.0.join("tmp"));
    let read_only = expect(
        c.upload_file("big", "iiwa-lift-v1", &junk).await,
        Code::FailedPrecondition,
        "cannot write its data folder",
    );
    assert!(!read_only.message().contains("/tmp"), "{read_only:?}");
    alive_with(&mut c, 1, 0).await;
    drop(spools);
    drop(server);
}

#[tokio::test]
async fn a_job_whose_save_cannot_be_written_goes_back_to_the_queue_and_resumes_when_it_can() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let d = c.dataset("d", vec![trajectory(40, 0)]).await;
    let settings = pb::TrainSettings {
        checkpoint_every: Some(100),
        report_every: Some(10),
        ..quick_settings(1_000_000)
    };
    let job = c.job(d.id, settings).await;
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id: job.id, after_seq: 0 }).await.unwrap().into_inner();
    while !matches!(stream.message().await.unwrap().unwrap().body, Some(Body::Checkpoint(_))) {}
    let folder = dir.path().join("jobs").join(job.id.to_string());
    let read_only = Mount::read_only(&folder);
    // Saves every 100 updates: the next one fails; the job goes back to the queue, not failed.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let j = c.jobs.get(pb::GetJobRequest { id: job.id }).await.unwrap().into_inner();
        match j.state() {
            pb::JobState::Queued => break,
            pb::JobState::Running if Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(100)).await
            }
            _ => panic!("back in the queue: {j:?}"),
        }
    }
    drop(read_only);
    // Claimed again after the scheduler's pause, from its last whole save.
    let resumed = loop {
        match stream.message().await.unwrap().expect("the job ended").body {
            Some(Body::Started(s)) if s.attempt == 2 => break s,
            Some(Body::Finished(f)) => panic!("{f:?}"),
            _ => {}
        }
    };
    assert!(resumed.resumed_from_step >= 100, "{resumed:?}");
    assert!(!folder.join("resume.partial").exists(), "a failed save leaves nothing half-written");
    c.jobs.cancel(pb::CancelJobRequest { id: job.id }).await.unwrap();
}

#[tokio::test]
async fn score_streams_a_large_dataset_in_bounded_memory_and_an_idle_server_gives_memory_back() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    // 200 000 transitions (171 MB as stored float64 arrays).
    let trajectories: Vec<pb::Trajectory> = (0..40).map(|i| trajectory(5000, i)).collect();
    let d = c
        .upload_trajectories("large", "iiwa-lift-v1", trajectories)
        .await
        .unwrap()
        .dataset
        .unwrap();
    assert_eq!(d.transitions, 200_000);
    let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id())).unwrap();
    let rss: u64 = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        .unwrap();
    println!("ciqld RSS after the upload: {} MB (peak {} MB)", rss >> 10, peak_rss(&server) >> 20);
    assert!(rss << 10 < 400 << 20, "freed upload memory is given back: RSS {} MB", rss >> 10);
    drop(c);
    server.signal(libc::SIGTERM);
    server.wait_exit(Duration::from_secs(60));

    // A fresh process, so that its peak is the Score call's alone.
    let server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let mut scored = c
        .datasets
        .score(pb::ScoreRequest { dataset_id: d.id, params: None, include_weights: true })
        .await
        .unwrap()
        .into_inner();
    let mut weights = 0;
    while let Some(m) = scored.message().await.unwrap() {
        if let Some(pb::score_response::Item::Weights(t)) = m.item {
            weights += t.weights.len();
        }
    }
    assert_eq!(weights, 200_000);
    let peak = peak_rss(&server);
    println!("ciqld peak RSS scoring 200 000 transitions with weights: {} MB", peak >> 20);
    assert!(peak < 350 << 20, "peak RSS {} MB", peak >> 20);
}
