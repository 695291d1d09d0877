//! The second hardening pass: each request that once broke the service for every caller,
//! against a real ciqld (port 0, temporary data folder), answered with a caller's status
//! naming the field, storing nothing, and leaving every other call working.
use std::path::Path;
use std::time::{Duration, Instant};

use ciql_proto::v1 as pb;
use ciql_tests::Server;
use ciql_tests::grpc::{Clients, header, quick_settings, trajectory};
use ciql_tests::hostile::{alive_with, expect, rss, wait_for_threads_to_end};
use hdf5_pure::{AttrValue, FileBuilder};
use pb::job_event::Body;
use tonic::Code;

async fn dataset(c: &mut Clients, name: &str) -> i64 {
    c.dataset(name, vec![trajectory(20, 1)]).await.id
}

fn sweep(dataset: i64) -> pb::CreateSweepRequest {
    pb::CreateSweepRequest {
        name: "s".into(),
        algorithms: vec!["ciql-a".into()],
        dataset_ids: vec![dataset],
        settings: Some(quick_settings(10)),
        ..Default::default()
    }
}

#[tokio::test]
async fn seeds_past_the_stores_range_and_repeated_or_countless_values_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--max-concurrent-jobs", "0"]);
    let mut c = Clients::new(server.channel().await, None);
    let mut sweeps = pb::sweeps_client::SweepsClient::new(server.channel().await);
    let d = dataset(&mut c, "d").await;
    let job = |seeds: Vec<u64>, dataset_ids: Vec<i64>| pb::CreateJobRequest {
        algorithm: "ciql-a".into(),
        dataset_ids,
        seeds,
        settings: Some(quick_settings(10)),
        ..Default::default()
    };
    let s =
        expect(c.jobs.create(job(vec![1 << 63], vec![d])).await, Code::InvalidArgument, "seeds[0]");
    assert!(s.message().contains("is outside [0, 9223372036854775807]"), "{}", s.message());
    expect(c.jobs.create(job(vec![0, u64::MAX], vec![d])).await, Code::InvalidArgument, "seeds[1]");
    // 100 000 dataset ids: refused by their count at once, not looked up one by one.
    let started = Instant::now();
    let many: Vec<i64> = (1..=100_000).collect();
    expect(c.jobs.create(job(vec![0], many)).await, Code::InvalidArgument, "dataset_ids");
    println!("100 000 dataset ids refused in {:?}", started.elapsed());
    assert!(started.elapsed() < Duration::from_secs(5), "{:?}", started.elapsed());
    let mut wide = sweep(d);
    wide.seeds = vec![i64::MAX as u64 + 1];
    expect(sweeps.create(wide).await, Code::InvalidArgument, "seeds[0]");
    for (field, change) in [
        ("seeds[1]: 0 is named twice (also at seeds[0])", 0),
        ("algorithms[1]", 1),
        ("dataset_ids[1]", 2),
        ("theta_n_deg[1]", 3),
    ] {
        let mut r = sweep(d);
        match change {
            0 => r.seeds = vec![0, 0],
            1 => r.algorithms = vec!["ciql-a".into(), "ciql-a".into()],
            2 => r.dataset_ids = vec![d, d],
            _ => r.theta_n_deg = vec![20.0, 20.0],
        }
        expect(sweeps.create(r).await, Code::InvalidArgument, field);
    }
    // Every listing still works for every caller, and nothing was stored.
    alive_with(&mut c, 1, 0).await;
    assert!(sweeps.list(pb::ListSweepsRequest {}).await.unwrap().into_inner().sweeps.is_empty());
    // The largest seed the stores hold is taken, listed and read back as it was sent.
    let top = i64::MAX as u64;
    let created = c.jobs.create(job(vec![top], vec![d])).await.unwrap().into_inner().jobs;
    assert_eq!(created[0].seed, top);
    let listed = c.jobs.list(pb::ListJobsRequest::default()).await.unwrap().into_inner().jobs;
    assert_eq!(listed[0].seed, top);
}

#[tokio::test]
async fn huge_finite_numbers_in_uploads_are_refused_naming_the_trajectory_step_and_slice() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let mut t = trajectory(20, 0);
    t.observations[3 * 50 + 8] = 1e30;
    let s = expect(
        c.upload_trajectories("big", "iiwa-lift-v1", vec![trajectory(20, 1), t]).await,
        Code::InvalidArgument,
        "trajectories[1].observations[158]",
    );
    assert!(
        s.message().contains("step 3, gripper_to_cube_pos[1]: 1e30 is outside"),
        "{}",
        s.message()
    );
    let mut t = trajectory(20, 0);
    t.actions[2 * 7 + 6] = 1e300;
    let s = expect(
        c.upload_trajectories("big", "iiwa-lift-v1", vec![t]).await,
        Code::InvalidArgument,
        "trajectories[0].actions[20]",
    );
    assert!(s.message().contains("step 2, grip: 1e300 is outside"), "{}", s.message());

    // The same in a robosuite HDF5 file: its states of 1e300 are refused with the demo.
    let path = dir.path().join("huge.hdf5");
    let mut states: Vec<f64> = trajectory(20, 0).observations;
    states[5 * 50 + 1] = 1e300;
    robosuite_file(&path, &states[..20 * 50], &states[50..], None);
    let s = expect(c.upload_file("h", "iiwa-lift-v1", &path).await, Code::InvalidArgument, "chunk");
    assert!(
        s.message().contains("\"demo_1\"/observations[251]: step 5, cube_pos[1]: 1e300"),
        "{}",
        s.message()
    );
    alive_with(&mut c, 0, 0).await;
}

/// A robosuite-layout file of one 20-step demo of `states` and `next_states` (20 x 50 each),
/// with an `env_args` attribute of `env_args` bytes when given.
fn robosuite_file(path: &Path, states: &[f64], next_states: &[f64], env_args: Option<usize>) {
    let mut builder = FileBuilder::new();
    let mut data = builder.create_group("data");
    data.set_attr("env", AttrValue::String("Lift".into()));
    if let Some(n) = env_args {
        data.set_attr("env_args", AttrValue::String(format!("\"{}\"", "x".repeat(n))));
    }
    let mut demo = data.create_group("demo_1");
    demo.create_dataset("states").with_f64_data(states).with_shape(&[20, 50]);
    demo.create_dataset("next_states").with_f64_data(next_states).with_shape(&[20, 50]);
    demo.create_dataset("actions").with_f64_data(&vec![0.1; 20 * 7]).with_shape(&[20, 7]);
    data.add_group(demo.finish());
    builder.add_group(data.finish());
    std::fs::write(path, builder.finish().unwrap()).unwrap();
}

#[tokio::test]
async fn hdf5_attributes_over_the_limit_are_refused_before_they_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let obs = trajectory(20, 0).observations;
    let small = dir.path().join("small.hdf5");
    robosuite_file(&small, &obs[..20 * 50], &obs[50..], Some(2000));
    let large = dir.path().join("large.hdf5");
    robosuite_file(&large, &obs[..20 * 50], &obs[50..], Some(64 << 20));
    let before = rss(&server);
    let s = expect(
        c.upload_file("large", "iiwa-lift-v1", &large).await,
        Code::ResourceExhausted,
        "data",
    );
    assert!(s.message().contains("attributes hold over 4 MiB"), "{}", s.message());
    // The 64 MiB attribute was not read into memory (the spool is on disk).
    let grew = rss(&server).saturating_sub(before);
    println!("refusing a 64 MiB attribute: RSS grew {} KiB", grew >> 10);
    assert!(grew < 48 << 20, "the server grew {} MiB reading a refused file", grew >> 20);
    alive_with(&mut c, 0, 0).await;
    let ok = c.upload_file("small", "iiwa-lift-v1", &small).await.unwrap().dataset.unwrap();
    assert_eq!(ok.trajectories, 1);
}

#[tokio::test]
async fn a_deleted_datasets_id_is_never_given_to_another() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--max-concurrent-jobs", "0"]);
    let mut c = Clients::new(server.channel().await, None);
    let first = dataset(&mut c, "a").await;
    let second = c.dataset("b", vec![trajectory(25, 2)]).await.id;
    c.datasets.delete(pb::DeleteDatasetRequest { id: second }).await.unwrap();
    let third = c.dataset("c", vec![trajectory(26, 3)]).await.id;
    assert!(third > second && second > first, "{first} {second} {third}");
    // A job on the deleted dataset's id is refused as not found, not given other data.
    expect(
        c.jobs
            .create(pb::CreateJobRequest {
                algorithm: "ciql-a".into(),
                dataset_ids: vec![second],
                ..Default::default()
            })
            .await,
        Code::NotFound,
        &format!("dataset {second}"),
    );
}

/// A gRPC codec that sends and receives raw bytes: a client that sends what it likes.
#[derive(Clone, Default)]
struct Raw;

impl tonic::codec::Codec for Raw {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = Raw;
    type Decoder = Raw;

    fn encoder(&mut self) -> Raw {
        Raw
    }

    fn decoder(&mut self) -> Raw {
        Raw
    }
}

impl tonic::codec::Encoder for Raw {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(
        &mut self,
        item: Vec<u8>,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        use bytes::BufMut as _;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for Raw {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn decode(
        &mut self,
        src: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Vec<u8>>, tonic::Status> {
        use bytes::Buf as _;
        Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
    }
}

async fn raw_unary(
    server: &Server,
    path: &'static str,
    body: Vec<u8>,
    auth: Option<&str>,
) -> tonic::Status {
    let mut grpc = tonic::client::Grpc::new(server.channel().await);
    grpc.ready().await.unwrap();
    let mut request = tonic::Request::new(body);
    if let Some(a) = auth {
        request.metadata_mut().insert("authorization", a.parse().unwrap());
    }
    let path = tonic::codegen::http::uri::PathAndQuery::from_static(path);
    match grpc.unary(request, path, Raw).await {
        Ok(_) => tonic::Status::ok(""),
        Err(s) => s,
    }
}

/// One unary gRPC call over plain HTTP/2 (hyper), with `grpc-timeout: timeout`: the
/// server's grpc-status and grpc-message.
async fn h2_call(
    addr: &str,
    path: &str,
    body: Vec<u8>,
    timeout: &str,
    auth: &str,
) -> (i32, String) {
    use http_body_util::BodyExt as _;
    let stream = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut send, conn) = hyper::client::conn::http2::handshake(
        hyper_util::rt::TokioExecutor::new(),
        hyper_util::rt::TokioIo::new(stream),
    )
    .await
    .unwrap();
    tokio::spawn(conn);
    let mut frame = vec![0u8];
    frame.extend((body.len() as u32).to_be_bytes());
    frame.extend(body);
    let request = hyper::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("grpc-timeout", timeout)
        .header("authorization", auth)
        .body(http_body_util::Full::new(bytes::Bytes::from(frame)))
        .unwrap();
    let response = send.send_request(request).await.unwrap();
    let mut headers = response.headers().clone();
    if !headers.contains_key("grpc-status") {
        let collected = response.into_body().collect().await.unwrap();
        headers = collected.trailers().cloned().unwrap_or_default();
    }
    let status = tonic::Status::from_header_map(&headers).expect("a grpc-status");
    (status.code() as i32, status.message().to_owned())
}

#[tokio::test]
async fn codes_are_the_same_everywhere_and_errors_quote_inputs_briefly() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &["--max-message-bytes", "65536", "--token", "s3cret"]);
    let mut c = Clients::new(server.channel().await, Some("s3cret"));
    let (d, _job, policy) = c.trained_policy().await;

    // A body that does not decode: INVALID_ARGUMENT, unary and server-streaming alike.
    for path in ["/ciql.v1.Jobs/Get", "/ciql.v1.Jobs/Watch", "/ciql.v1.Policies/Act"] {
        let s = raw_unary(&server, path, vec![0xff, 0xff, 0xff, 0x0f], Some("Bearer s3cret")).await;
        assert_eq!(s.code(), Code::InvalidArgument, "{path}: {s:?}");
        assert!(s.message().contains("not a valid protobuf message"), "{path}: {s:?}");
    }
    // The Bearer scheme is case-insensitive (RFC 7235); a wrong token is still refused.
    let get = pb::GetDatasetRequest { id: d, ..Default::default() };
    let bytes = prost::Message::encode_to_vec(&get);
    assert_eq!(
        raw_unary(&server, "/ciql.v1.Datasets/Get", bytes.clone(), Some("bearer s3cret"))
            .await
            .code(),
        Code::Ok
    );
    assert_eq!(
        raw_unary(&server, "/ciql.v1.Datasets/Get", bytes.clone(), Some("BEARER  s3cret"))
            .await
            .code(),
        Code::Ok
    );
    assert_eq!(
        raw_unary(&server, "/ciql.v1.Datasets/Get", bytes, Some("bearer s3cre")).await.code(),
        Code::Unauthenticated
    );

    // Over --max-message-bytes: RESOURCE_EXHAUSTED for Act, RecoverReward and Upload alike.
    let big = vec![0.1f32; 50 * 400];
    let act = pb::ActRequest { policy_id: policy, observations: big.clone(), ..Default::default() };
    expect(c.policies.act(act).await, Code::ResourceExhausted, "--max-message-bytes");
    let reward = pb::RecoverRewardRequest {
        policy_id: policy,
        input: Some(pb::recover_reward_request::Input::Transitions(pb::Transitions {
            observations: big.clone(),
            actions: vec![0.0; 7 * 400],
            next_observations: big,
        })),
        ..Default::default()
    };
    expect(c.policies.recover_reward(reward).await, Code::ResourceExhausted, "--max-message-bytes");
    let upload = vec![
        header("u", "iiwa-lift-v1", pb::DatasetFormat::Hdf5),
        pb::UploadRequest { item: Some(pb::upload_request::Item::Chunk(vec![0u8; 100_000])) },
    ];
    expect(
        c.datasets.upload(tokio_stream::iter(upload)).await,
        Code::ResourceExhausted,
        "--max-message-bytes",
    );

    // A caller's deadline is DEADLINE_EXCEEDED from the server, every time. (tonic's client
    // runs a timer of its own on the same deadline and reports CANCELLED when it fires
    // first, so the call goes out over plain HTTP/2, as grpc-go or grpc-python send it.)
    let long = pb::EvaluateRequest {
        policy_id: policy,
        episodes: 1000,
        horizon: 10_000,
        ..Default::default()
    };
    let addr = server.url.trim_start_matches("http://");
    for _ in 0..3 {
        let body = prost::Message::encode_to_vec(&long);
        let (code, message) =
            h2_call(addr, "/ciql.v1.Policies/Evaluate", body, "300m", "Bearer s3cret").await;
        assert_eq!(code, Code::DeadlineExceeded as i32, "{message}");
        assert!(message.contains("deadline"), "{message}");
    }
    // A cancelled evaluation stops before its next step; its thread must be
    // gone before memory is measured below, and soon.
    let waited = wait_for_threads_to_end(&server, "evaluate", Duration::from_secs(2));
    println!(
        "the cancelled evaluations' threads ended {} ms after their deadlines",
        waited.as_millis()
    );

    // Long inputs are quoted briefly and escaped: the status stays small enough for any
    // client, and still says what was wrong.
    for (name, escaped) in [("n".repeat(20_000), "nnnn"), ("\u{202e}".repeat(10_000), "\\u{202e}")]
    {
        let s = expect(
            c.upload_trajectories(&name, "iiwa-lift-v1", vec![trajectory(20, 0)]).await,
            Code::InvalidArgument,
            "header.name",
        );
        assert!(s.message().len() < 2100 && s.message().contains(escaped), "{}", s.message().len());
        assert!(!s.message().contains('\u{202e}'), "a bidirectional mark reached the caller");
    }
    let act = pb::ActRequest {
        policy_id: policy,
        checkpoint: "c".repeat(20_000),
        observations: vec![0.1; 50],
        ..Default::default()
    };
    let s = expect(c.policies.act(act).await, Code::InvalidArgument, "checkpoint");
    assert!(s.message().contains("(20000 characters)"), "{}", s.message());

    // 1 000 hostile Act calls: each refused with its field, never INTERNAL, memory flat.
    let hostile = |i: usize| -> pb::ActRequest {
        let mut observations = vec![0.1f32; 50 * (1 + i % 3)];
        match i % 5 {
            0 => observations[i % 50] = f32::NAN,
            1 => observations[i % 50] = f32::INFINITY,
            2 => observations[i % 50] = 3.0e38,
            3 => observations.truncate(49),
            _ => observations.clear(),
        }
        pb::ActRequest { policy_id: policy, observations, ..Default::default() }
    };
    for i in 0..100 {
        let _ = c.policies.act(hostile(i)).await;
    }
    let before = rss(&server);
    for i in 0..1000 {
        let s = c.policies.act(hostile(i)).await.expect_err("hostile");
        assert_eq!(s.code(), Code::InvalidArgument, "{i}: {s:?}");
    }
    let grew = rss(&server).saturating_sub(before);
    println!("1 000 hostile Act calls: RSS grew {} KiB", grew >> 10);
    assert!(grew < 8 << 20, "1 000 refused Act calls grew the server by {} KiB", grew >> 10);
    alive_with(&mut c, 1, 1).await;
}

#[tokio::test]
async fn renders_give_their_memory_back() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let d = dataset(&mut c, "d").await;
    async fn one(c: &mut Clients, dataset_id: i64) {
        let r = pb::RenderDatasetRequest { dataset_id, ..Default::default() };
        let mut stream = c.datasets.render(r).await.unwrap().into_inner();
        while stream.message().await.unwrap().is_some() {}
    }
    // The first renders set up what every later one shares (Mesa's, MuJoCo's, the
    // encoder's); what follows must not grow.
    for _ in 0..3 {
        one(&mut c, d).await;
    }
    let before = rss(&server);
    for _ in 0..30 {
        one(&mut c, d).await;
    }
    let grew = rss(&server).saturating_sub(before);
    println!("30 renders: RSS {} MiB -> {} MiB", before >> 20, rss(&server) >> 20);
    assert!(grew < 50 << 20, "30 renders grew the server by {} MiB", grew >> 20);
}

#[tokio::test]
async fn sigterm_with_streams_open_tells_them_and_exits_within_3_s_with_no_step_taken() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let (d, _, policy) = c.trained_policy().await;
    let long =
        c.job(d, pb::TrainSettings { report_every: Some(10), ..quick_settings(1_000_000) }).await;
    // A Watch of the running job, a Control session and an upload left open.
    let mut watch =
        c.jobs.watch(pb::WatchJobRequest { id: long.id, after_seq: 0 }).await.unwrap().into_inner();
    loop {
        match watch.message().await.unwrap().and_then(|e| e.body) {
            Some(Body::Progress(_)) => break,
            Some(_) => {}
            None => panic!("the watch ended before the job trained"),
        }
    }
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::ControlRequest {
        item: Some(pb::control_request::Item::Open(pb::ControlOpen {
            policy_id: policy,
            ..Default::default()
        })),
    })
    .await
    .unwrap();
    tx.send(pb::ControlRequest {
        item: Some(pb::control_request::Item::Observation(pb::ControlObservation {
            tick: 1,
            values: vec![0.1; 50],
        })),
    })
    .await
    .unwrap();
    let mut control = c
        .policies
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    assert!(control.message().await.unwrap().is_some());
    let (up_tx, up_rx) = tokio::sync::mpsc::channel(4);
    up_tx.send(header("open", "iiwa-lift-v1", pb::DatasetFormat::Hdf5)).await.unwrap();
    up_tx
        .send(pb::UploadRequest { item: Some(pb::upload_request::Item::Chunk(vec![1u8; 1000])) })
        .await
        .unwrap();
    let mut datasets = c.datasets.clone();
    let upload = tokio::spawn(async move {
        datasets.upload(tokio_stream::wrappers::ReceiverStream::new(up_rx)).await
    });

    let stopping = Instant::now();
    server.signal(libc::SIGTERM);
    let told = |s: tonic::Status| assert_eq!(s.code(), Code::Unavailable, "{s:?}");
    // The watch drains what the job reported, then is told the server is stopping.
    loop {
        match watch.message().await {
            Ok(Some(_)) => {}
            Ok(None) => panic!("the watch ended without a status"),
            Err(s) => break told(s),
        }
    }
    loop {
        match control.message().await {
            Ok(Some(_)) => {}
            Ok(None) => panic!("the control stream ended without a status"),
            Err(s) => break told(s),
        }
    }
    told(upload.await.unwrap().expect_err("the upload was not stored"));
    let status = server.wait_exit(Duration::from_secs(10));
    let took = stopping.elapsed();
    println!("SIGTERM with a Watch, a Control session and an upload open: exited in {took:?}");
    assert!(status.success(), "{status:?}");
    assert!(took < Duration::from_secs(3), "ciqld took {took:?} to stop with streams open");
    drop((tx, up_tx));

    // Restarted: the job waits in the queue where it saved (no update after the signal was
    // stored as done), and the half-sent upload left nothing.
    let server = Server::start(dir.path(), &["--max-concurrent-jobs", "0"]);
    let mut c = Clients::new(server.channel().await, None);
    let job = c.jobs.get(pb::GetJobRequest { id: long.id }).await.unwrap().into_inner();
    assert_eq!(job.state(), pb::JobState::Queued, "{job:?}");
    assert!(job.step < 1_000_000);
    alive_with(&mut c, 1, 2).await;
}
