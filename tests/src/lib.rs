//! Shared harness of the end-to-end tests: the real `ciqld` and `ciql` binaries, a real
//! port (0, picked by the kernel), a real SQLite file in a temporary data folder, and a real
//! PostgreSQL server ([`postgres`]) where a test runs against one.
//!
//! The binaries are the ones cargo built beside this test executable (`make test` builds
//! them first with `cargo build --bins`).
pub mod postgres;
pub mod s3;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The checkout's root folder.
pub fn checkout() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// Path of a workspace binary built in the same profile as the running test.
pub fn bin(name: &str) -> PathBuf {
    // A test executable lives in target/<profile>/deps/, a binary of this crate (the
    // cluster benchmark) in target/<profile>/, beside the workspace's binaries.
    let exe = std::env::current_exe().expect("current_exe");
    let dir = exe.parent().expect("the executable's folder");
    let profile_dir =
        if dir.ends_with("deps") { dir.parent().expect("target/<profile>") } else { dir };
    let path = profile_dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build the binaries first (`cargo build --bins`; `make test` does)",
        path.display()
    );
    path
}

/// A command for a workspace binary, run as a user would: cargo and nextest put the build
/// scripts' link folders on LD_LIBRARY_PATH for tests, which would hide a broken rpath.
pub fn command(name: &str) -> Command {
    let mut command = Command::new(bin(name));
    command.env_remove("LD_LIBRARY_PATH");
    command
}

/// Runs a binary to completion with the given arguments.
pub fn run(name: &str, args: &[&str]) -> Output {
    command(name).args(args).output().unwrap_or_else(|e| panic!("running {name}: {e}"))
}

/// A `ciqld serve` child process; killed when dropped.
pub struct Server {
    pub child: Child,
    /// `http://127.0.0.1:PORT`, for clients.
    pub url: String,
    pub data_dir: PathBuf,
}

impl Server {
    /// Starts `ciqld serve` on 127.0.0.1:0 over `data_dir`, waiting (at most 60 s) for the
    /// `ciqld: listening on ADDR` line that tells which port it got.
    pub fn start(data_dir: &Path, extra: &[&str]) -> Server {
        Self::spawn(data_dir, extra, &[], "warn", Stdio::inherit())
    }

    /// As [`Server::start`], with the variables `env` set (an S3 endpoint's, for one).
    pub fn start_with_env(data_dir: &Path, extra: &[&str], env: &[(String, String)]) -> Server {
        Self::spawn(data_dir, extra, env, "warn", Stdio::inherit())
    }

    /// As [`Server::start`], logging with filter `log` (CIQL_LOG) into the file `log_file`.
    pub fn start_logging(data_dir: &Path, extra: &[&str], log: &str, log_file: &Path) -> Server {
        let file = std::fs::File::create(log_file).expect("creating the log file");
        Self::spawn(data_dir, extra, &[], log, Stdio::from(file))
    }

    fn spawn(
        data_dir: &Path,
        extra: &[&str],
        env: &[(String, String)],
        log: &str,
        stderr: Stdio,
    ) -> Server {
        let mut child = command("ciqld")
            .args(["serve", "--addr", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(extra)
            .envs(env.iter().map(|(k, v)| (k, v)))
            .env("CIQL_LOG", log)
            .env("NO_COLOR", "1")
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("spawning ciqld");
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(stdout).lines();
            let first = lines.next().and_then(Result::ok);
            let _ = tx.send(first);
            // Keep draining so ciqld never blocks on a full pipe.
            for _ in lines {}
        });
        let line = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("ciqld printed no address within 60 s")
            .expect("ciqld exited before listening");
        let addr = line
            .strip_prefix("ciqld: listening on ")
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"));
        Server { child, url: format!("http://{addr}"), data_dir: data_dir.to_path_buf() }
    }

    /// Sends a signal (SIGTERM, SIGINT, SIGKILL) to the server process.
    pub fn signal(&self, signal: libc::c_int) {
        let pid = libc::pid_t::try_from(self.child.id()).expect("pid fits pid_t");
        // SAFETY: kill(2) on our own child's pid; no memory is shared.
        let rc = unsafe { libc::kill(pid, signal) };
        assert_eq!(rc, 0, "kill({pid}, {signal})");
    }

    /// Waits up to `limit` for the process to exit and returns its exit status.
    pub fn wait_exit(&mut self, limit: Duration) -> std::process::ExitStatus {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return status;
            }
            assert!(Instant::now() < deadline, "ciqld did not exit within {limit:?}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// A gRPC channel to this server.
    pub async fn channel(&self) -> tonic::transport::Channel {
        tonic::transport::Endpoint::from_shared(self.url.clone())
            .expect("valid url")
            .connect()
            .await
            .expect("connecting to ciqld")
    }

    /// Runs the `ciql` client against this server.
    pub fn ciql(&self, args: &[&str]) -> Output {
        command("ciql").arg("--addr").arg(&self.url).args(args).output().expect("running ciql")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits (at most 30 s) until `done` holds, for what a server does just after it has said a
/// job ended (the stream's last event); panics naming `what` otherwise.
pub async fn eventually(what: &str, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < Duration::from_secs(30), "after 30 s: {what}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// stdout of a finished command as text.
pub fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// Runs the scripted demonstrator (`ciqld demos generate`) into `out` and returns the
/// observation file it wrote.
pub fn generate(out: &Path, quality: &str, count: usize, seed: u64) -> PathBuf {
    let output = command("ciqld")
        .args([
            "demos",
            "generate",
            "--quality",
            quality,
            "--count",
            &count.to_string(),
            "--seed",
            &seed.to_string(),
            "--json",
            "--out",
        ])
        .arg(out)
        .output()
        .expect("running ciqld demos generate");
    assert!(output.status.success(), "{output:?}");
    out.join(format!("{quality}_{count}.obs.hdf5"))
}

/// gRPC clients of one server, adding the bearer token (if any) to every call.
/// What the hardening tests share: reading a server's memory, expecting a refusal that names
/// its field, and checking that the server is alive and stored nothing more.
pub mod hostile {
    use tonic::Code;

    use super::Server;
    use super::grpc::Clients;
    use ciql_proto::v1 as pb;

    fn status_kb(server: &Server, key: &str) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id()))
            .expect("reading /proc/PID/status");
        let line = status
            .lines()
            .find(|l| l.starts_with(key))
            .unwrap_or_else(|| panic!("{key} in /proc/PID/status"));
        line.split_whitespace().nth(1).and_then(|kb| kb.parse::<u64>().ok()).expect("a size in kB")
    }

    /// The server's peak resident memory (VmHWM), bytes.
    pub fn peak_rss(server: &Server) -> u64 {
        status_kb(server, "VmHWM:") * 1024
    }

    /// The server's resident memory now (VmRSS), bytes.
    pub fn rss(server: &Server) -> u64 {
        status_kb(server, "VmRSS:") * 1024
    }

    /// Each of the server's threads named `name`: its nice value and scheduling policy (5 is
    /// SCHED_IDLE), from /proc/PID/task/TID/stat; empty when none runs.
    pub fn threads_named(server: &Server, name: &str) -> Vec<(i64, i64)> {
        let Ok(tasks) = std::fs::read_dir(format!("/proc/{}/task", server.child.id())) else {
            return Vec::new();
        };
        tasks
            .flatten()
            .filter(|t| {
                std::fs::read_to_string(t.path().join("comm")).is_ok_and(|c| c.trim_end() == name)
            })
            .filter_map(|t| {
                let stat = std::fs::read_to_string(t.path().join("stat")).ok()?;
                // After the command's closing parenthesis: state is field 3, nice field 19,
                // policy field 41.
                let fields: Vec<&str> = stat[stat.rfind(')')? + 2..].split_whitespace().collect();
                Some((fields.get(16)?.parse().ok()?, fields.get(38)?.parse().ok()?))
            })
            .collect()
    }

    /// Waits until none of the server's threads is named `name` (a background evaluation or
    /// render winding down after its caller went away), at most `timeout`; how long it took.
    pub fn wait_for_threads_to_end(
        server: &Server,
        name: &str,
        timeout: std::time::Duration,
    ) -> std::time::Duration {
        let started = std::time::Instant::now();
        while !threads_named(server, name).is_empty() {
            assert!(
                started.elapsed() < timeout,
                "a thread named {name:?} still runs after {timeout:?}"
            );
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        started.elapsed()
    }

    /// The call failed with `code`, its message naming `field`; the status, for more checks.
    pub fn expect<T: std::fmt::Debug>(
        result: Result<T, tonic::Status>,
        code: Code,
        field: &str,
    ) -> tonic::Status {
        let status = result.expect_err("the call should fail");
        assert_eq!(status.code(), code, "{field}: {status:?}");
        assert!(status.message().contains(field), "{field:?} not named in {:?}", status.message());
        status
    }

    /// The server answers and holds exactly `datasets` datasets and `jobs` jobs.
    pub async fn alive_with(c: &mut Clients, datasets: usize, jobs: usize) {
        let d = c
            .datasets
            .list(pb::ListDatasetsRequest::default())
            .await
            .expect("the server is alive")
            .into_inner()
            .datasets;
        assert_eq!(d.len(), datasets, "{d:?}");
        let j = c
            .jobs
            .list(pb::ListJobsRequest::default())
            .await
            .expect("the server is alive")
            .into_inner()
            .jobs;
        assert_eq!(j.len(), jobs, "{j:?}");
    }
}

pub mod grpc {
    use ciql_proto::v1 as pb;
    use pb::datasets_client::DatasetsClient;
    use pb::jobs_client::JobsClient;
    use pb::policies_client::PoliciesClient;
    use tonic::service::interceptor::InterceptedService;
    use tonic::transport::Channel;

    #[derive(Clone)]
    pub struct Token(pub Option<String>);

    impl tonic::service::Interceptor for Token {
        fn call(
            &mut self,
            mut request: tonic::Request<()>,
        ) -> Result<tonic::Request<()>, tonic::Status> {
            if let Some(t) = &self.0 {
                request
                    .metadata_mut()
                    .insert("authorization", format!("Bearer {t}").parse().expect("ascii token"));
            }
            Ok(request)
        }
    }

    pub type Svc = InterceptedService<Channel, Token>;

    pub struct Clients {
        pub datasets: DatasetsClient<Svc>,
        pub jobs: JobsClient<Svc>,
        pub policies: PoliciesClient<Svc>,
    }

    impl Clients {
        pub fn new(channel: Channel, token: Option<&str>) -> Self {
            let token = Token(token.map(str::to_owned));
            Self {
                datasets: DatasetsClient::with_interceptor(channel.clone(), token.clone()),
                jobs: JobsClient::with_interceptor(channel.clone(), token.clone()),
                policies: PoliciesClient::with_interceptor(channel, token),
            }
        }

        /// Uploads an HDF5 file in 64 KiB chunks.
        pub async fn upload_file(
            &mut self,
            name: &str,
            env: &str,
            path: &std::path::Path,
        ) -> Result<pb::UploadResponse, tonic::Status> {
            let bytes = std::fs::read(path).expect("reading the file to upload");
            let mut messages = vec![header(name, env, pb::DatasetFormat::Hdf5)];
            messages.extend(bytes.chunks(64 << 10).map(|c| pb::UploadRequest {
                item: Some(pb::upload_request::Item::Chunk(c.to_vec())),
            }));
            self.datasets
                .upload(tokio_stream::iter(messages))
                .await
                .map(tonic::Response::into_inner)
        }

        /// Uploads structured trajectories, one per message.
        pub async fn upload_trajectories(
            &mut self,
            name: &str,
            env: &str,
            trajectories: Vec<pb::Trajectory>,
        ) -> Result<pb::UploadResponse, tonic::Status> {
            let mut messages = vec![header(name, env, pb::DatasetFormat::Trajectories)];
            messages.extend(trajectories.into_iter().map(|t| pb::UploadRequest {
                item: Some(pb::upload_request::Item::Trajectory(t)),
            }));
            self.datasets
                .upload(tokio_stream::iter(messages))
                .await
                .map(tonic::Response::into_inner)
        }

        /// Uploads `trajectories` as dataset `name` on Lift; the stored dataset.
        pub async fn dataset(
            &mut self,
            name: &str,
            trajectories: Vec<pb::Trajectory>,
        ) -> pb::Dataset {
            self.upload_trajectories(name, "iiwa-lift-v1", trajectories)
                .await
                .expect("upload")
                .dataset
                .expect("the stored dataset")
        }

        /// Creates one CIQL-A job on `dataset` with `settings`; the queued job.
        pub async fn job(&mut self, dataset: i64, settings: pb::TrainSettings) -> pb::Job {
            self.jobs
                .create(pb::CreateJobRequest {
                    algorithm: "ciql-a".into(),
                    dataset_ids: vec![dataset],
                    settings: Some(settings),
                    ..Default::default()
                })
                .await
                .expect("create a job")
                .into_inner()
                .jobs
                .remove(0)
        }

        /// A policy trained for 10 updates on a fresh 30-step dataset `d`, watched to its
        /// end: (dataset id, job id, policy id).
        pub async fn trained_policy(&mut self) -> (i64, i64, i64) {
            let d = self.dataset("d", vec![trajectory(30, 0)]).await;
            let job = self.job(d.id, quick_settings(10)).await;
            match &self.watch_to_end(job.id, 0).await.last().expect("events").body {
                Some(pb::job_event::Body::Finished(f)) => (d.id, job.id, f.policy_id),
                other => panic!("the job did not finish: {other:?}"),
            }
        }

        /// Every event of job `id` after `after_seq` until it finishes (the snapshot first).
        pub async fn watch_to_end(&mut self, id: i64, after_seq: i64) -> Vec<pb::JobEvent> {
            let mut stream = self
                .jobs
                .watch(pb::WatchJobRequest { id, after_seq })
                .await
                .expect("watch")
                .into_inner();
            let mut events = Vec::new();
            while let Some(event) = stream.message().await.expect("watch stream") {
                events.push(event);
            }
            events
        }
    }

    pub fn header(name: &str, env: &str, format: pb::DatasetFormat) -> pb::UploadRequest {
        pb::UploadRequest {
            item: Some(pb::upload_request::Item::Header(pb::UploadHeader {
                name: name.into(),
                env: env.into(),
                format: format.into(),
                description: String::new(),
            })),
        }
    }

    /// A smooth synthetic Lift trajectory of `len` actions (50-number observations).
    pub fn trajectory(len: usize, seed: u64) -> pb::Trajectory {
        let observations = (0..=len)
            .flat_map(|t| {
                (0..50)
                    .map(move |i| ((t as f64) * 0.01 + (i as f64) * 0.1 + seed as f64).sin() * 0.3)
            })
            .collect();
        let actions = (0..len)
            .flat_map(|t| (0..7).map(move |i| ((t + i) as f64 * 0.05 + seed as f64).cos() * 0.5))
            .collect();
        pb::Trajectory {
            name: format!("synthetic_{seed}"),
            observations,
            actions,
            rewards: vec![0.0; len],
            labels: vec![],
        }
    }

    /// Small, fast training settings for tests.
    pub fn quick_settings(updates: u64) -> pb::TrainSettings {
        pb::TrainSettings {
            updates: Some(updates),
            batch: Some(32),
            hidden: vec![64, 64],
            warmup_steps: Some(200),
            screen_every: Some(0),
            test_episodes: Some(2),
            test_seeds: Some(1),
            test_horizon: Some(40),
            train_horizon: Some(100),
            report_every: Some(50),
            ..Default::default()
        }
    }
}
