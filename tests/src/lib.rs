//! Shared harness of the end-to-end tests: the real `ciqld` and `ciql` binaries, a real
//! port (0, picked by the kernel), a real SQLite file in a temporary data folder.
//!
//! The binaries are the ones cargo built beside this test executable (`make test` builds
//! them first with `cargo build --bins`).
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
    // The test executable lives in target/<profile>/deps/; binaries in target/<profile>/.
    let exe = std::env::current_exe().expect("current_exe");
    let profile_dir = exe.parent().and_then(Path::parent).expect("target/<profile>/deps/<test>");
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
        let mut child = command("ciqld")
            .args(["serve", "--addr", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(extra)
            .env("CIQL_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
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
        let addr = line.strip_prefix("ciqld: listening on ").unwrap_or_else(|| panic!("unexpected first line {line:?}"));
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
        command("ciql")
            .arg("--addr")
            .arg(&self.url)
            .args(args)
            .output()
            .expect("running ciql")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// stdout of a finished command as text.
pub fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}
