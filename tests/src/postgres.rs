//! A real PostgreSQL server for tests: `initdb` and `pg_ctl` of the machine's PostgreSQL
//! (`/usr/lib/postgresql/*/bin`, or `CIQL_PG_BIN`) in a temporary folder, on a free port of
//! 127.0.0.1, trusting local connections; stopped and removed when dropped. initdb refuses
//! to run as root, so as root the cluster belongs to (and runs as) the `postgres` user.
//!
//! Each test takes a database of its own ([`Postgres::database`]), so tests share one server
//! per test process without seeing each other's rows.
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};

/// A running PostgreSQL cluster.
pub struct Postgres {
    dir: tempfile::TempDir,
    bin: PathBuf,
    port: u16,
    databases: AtomicUsize,
}

/// The folder of PostgreSQL's server binaries: `CIQL_PG_BIN`, else the newest
/// `/usr/lib/postgresql/N/bin` with an initdb. Panics with what to install when none is.
pub fn bin_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("CIQL_PG_BIN") {
        return PathBuf::from(dir);
    }
    let mut found: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let version = e.file_name().to_str()?.parse::<u32>().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").exists().then_some((version, bin))
        })
        .collect();
    found.sort();
    found.pop().map(|(_, bin)| bin).unwrap_or_else(|| {
        panic!(
            "these tests start a real PostgreSQL server, and none is installed: no \
             /usr/lib/postgresql/*/bin/initdb (install Debian's postgresql package, as \
             `make deps` does as root, or point CIQL_PG_BIN at a folder with initdb and pg_ctl)"
        )
    })
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// `program args...`, as the `postgres` user when this process is root.
fn as_owner(program: &Path) -> Command {
    if is_root() {
        let mut c = Command::new("runuser");
        c.args(["-u", "postgres", "--"]).arg(program);
        c
    } else {
        Command::new(program)
    }
}

fn run(mut command: Command, what: &str) {
    let out = command
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("{what}: could not run it: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

impl Postgres {
    /// initdb, then start the server and wait until it accepts connections. Commits are not
    /// flushed (fsync off): fast, and a test's server never crashes.
    pub fn start() -> Postgres {
        Self::start_with("-c fsync=off -c synchronous_commit=off -c full_page_writes=off")
    }

    /// As [`Postgres::start`], every commit durable (PostgreSQL's defaults): for crashing it
    /// on purpose ([`Postgres::restart_immediate`]), as the soak does.
    pub fn start_durable() -> Postgres {
        Self::start_with("")
    }

    fn start_with(durability: &str) -> Postgres {
        let bin = bin_dir();
        let dir = tempfile::Builder::new().prefix("ciql-pg-").tempdir().expect("a temp folder");
        if is_root() {
            // The cluster's folder must belong to the user that runs it.
            run(
                {
                    let mut c = Command::new("chown");
                    c.args(["postgres:postgres"]).arg(dir.path());
                    c
                },
                "chown of the cluster folder to postgres",
            );
        }
        let data = dir.path().join("data");
        run(
            {
                let mut c = as_owner(&bin.join("initdb"));
                c.arg("-D").arg(&data).args([
                    "-U",
                    "ciql",
                    "--auth=trust",
                    "-E",
                    "UTF8",
                    "--locale=C",
                    "--no-sync",
                ]);
                c
            },
            "initdb",
        );
        // A few tries: another process may take the free port between the probe and start.
        for attempt in 0.. {
            let port = free_port();
            let mut c = as_owner(&bin.join("pg_ctl"));
            c.arg("-D").arg(&data).arg("-l").arg(dir.path().join("server.log")).args([
                "-w",
                "-t",
                "60",
                "-o",
                &format!(
                    "-p {port} -c listen_addresses=127.0.0.1 -k {} {durability} -c max_connections=200",
                    dir.path().display()
                ),
                "start",
            ]);
            let out = c.stdin(Stdio::null()).output().expect("running pg_ctl start");
            if out.status.success() {
                return Postgres { dir, bin, port, databases: AtomicUsize::new(0) };
            }
            let log = std::fs::read_to_string(dir.path().join("server.log")).unwrap_or_default();
            assert!(
                attempt < 3,
                "pg_ctl start failed ({}):\n{}\n{log}",
                out.status,
                String::from_utf8_lossy(&out.stderr)
            );
        }
        unreachable!()
    }

    /// `pg_ctl restart -m immediate`: every connection dropped at once, no checkpoint (as a
    /// crash does), the server back on the same port once it has recovered.
    pub fn restart_immediate(&self) {
        run(
            {
                let mut c = as_owner(&self.bin.join("pg_ctl"));
                c.arg("-D").arg(self.dir.path().join("data")).args([
                    "-m",
                    "immediate",
                    "-w",
                    "-t",
                    "60",
                    "-l",
                ]);
                c.arg(self.dir.path().join("server.log")).arg("restart");
                c
            },
            "pg_ctl restart -m immediate",
        );
    }

    /// The port it listens on (127.0.0.1).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// A new, empty database on this server; its `postgres://` URL.
    pub fn database(&self) -> String {
        let name = format!("ciql_{}", self.databases.fetch_add(1, Ordering::Relaxed));
        run(
            {
                let mut c = Command::new(self.bin.join("createdb"));
                c.args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-U", "ciql", &name]);
                c
            },
            "createdb",
        );
        format!("postgres://ciql@127.0.0.1:{}/{name}", self.port)
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let mut c = as_owner(&self.bin.join("pg_ctl"));
        c.arg("-D").arg(self.dir.path().join("data")).args(["-m", "immediate", "-w", "stop"]);
        let _ = c.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null()).status();
    }
}

/// The database a test's ciqld uses: its data folder's SQLite file, or a fresh database on
/// a real PostgreSQL server of the test's own (`--database postgres://...`).
pub enum Db {
    Sqlite,
    /// The server lives as long as the test holds this.
    Postgres {
        server: Postgres,
        url: String,
    },
}

impl Db {
    pub fn sqlite() -> Db {
        Db::Sqlite
    }

    /// Starts a PostgreSQL server and takes a database on it.
    pub fn postgres() -> Db {
        let server = Postgres::start();
        let url = server.database();
        Db::Postgres { server, url }
    }

    /// `ciqld serve` over `data_dir` with `extra` flags, on this database.
    pub fn start(&self, data_dir: &Path, extra: &[&str]) -> crate::Server {
        match self {
            Db::Sqlite => crate::Server::start(data_dir, extra),
            Db::Postgres { url, .. } => {
                // A fixed name: a restarted server takes its own interrupted jobs back at
                // once, as a restarted worker of the same name does.
                let mut flags = vec!["--database", url.as_str(), "--name", "serve-1"];
                flags.extend_from_slice(extra);
                let server = crate::Server::start(data_dir, &flags);
                assert!(
                    !data_dir.join("ciql.db").exists(),
                    "ciqld on {url} made a SQLite file in its data folder"
                );
                server
            }
        }
    }
}

/// A `ciqld worker` child process; killed when dropped.
pub struct Worker {
    pub child: std::process::Child,
    pub name: String,
}

impl Worker {
    /// `ciqld worker --database URL --artifacts STORE --name NAME` with `extra` flags and the
    /// variables `env`, its log (CIQL_LOG=info) in `log`.
    pub fn start(
        url: &str,
        artifacts: &str,
        name: &str,
        extra: &[&str],
        env: &[(String, String)],
        log: &Path,
    ) -> Worker {
        let file = std::fs::File::create(log).expect("creating the worker's log");
        let child = crate::command("ciqld")
            .args(["worker", "--database", url, "--artifacts", artifacts])
            .args(["--name", name])
            .args(extra)
            .envs(env.iter().map(|(k, v)| (k, v)))
            .env("CIQL_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::from(file))
            .spawn()
            .expect("spawning ciqld worker");
        Worker { child, name: name.to_owned() }
    }

    /// Sends `signal` (SIGKILL, SIGTERM) to the worker.
    pub fn signal(&self, signal: libc::c_int) {
        let pid = libc::pid_t::try_from(self.child.id()).expect("pid fits pid_t");
        // SAFETY: kill(2) on our own child's pid.
        assert_eq!(unsafe { libc::kill(pid, signal) }, 0, "kill({pid}, {signal})");
    }

    /// Waits for the worker to exit.
    pub fn wait(&mut self) -> std::process::ExitStatus {
        self.child.wait().expect("waiting for the worker")
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The bucket a [`Cluster::start_with_bucket`] keeps its artifacts in.
pub const BUCKET: &str = "ciql";
/// Their prefix in it.
pub const PREFIX: &str = "lab/artifacts";

/// One `ciqld serve --max-concurrent-jobs 0` (it trains nothing) on a fresh database of a
/// real PostgreSQL server, with an artifact store for workers to share: a folder, or a bucket
/// of a real S3-compatible server where every process keeps its own local copy (as machines
/// that share nothing but the database and the bucket). Workers are started with
/// [`Cluster::worker`], each logging into the cluster's folder.
pub struct Cluster {
    _pg: Postgres,
    pub url: String,
    pub dir: tempfile::TempDir,
    pub server: crate::Server,
    /// The S3 server, where the artifacts are in a bucket.
    pub s3: Option<crate::s3::S3>,
}

impl Cluster {
    /// The artifacts in a shared folder.
    pub fn start() -> Cluster {
        Self::start_sharing(None, &[], &[])
    }

    /// The artifacts in a shared folder, the API process started with `extra` flags and the
    /// variables `env` too.
    pub fn start_with(extra: &[&str], env: &[(String, String)]) -> Cluster {
        Self::start_sharing(None, extra, env)
    }

    /// The artifacts in `s3://ciql/lab/artifacts` on a real S3-compatible server.
    pub fn start_with_bucket() -> Cluster {
        Self::start_sharing(Some(crate::s3::S3::start(&[BUCKET])), &[], &[])
    }

    fn start_sharing(
        s3: Option<crate::s3::S3>,
        extra: &[&str],
        more_env: &[(String, String)],
    ) -> Cluster {
        let pg = Postgres::start();
        let url = pg.database();
        let dir = tempfile::tempdir().expect("a temp folder");
        let artifacts = Self::location(dir.path(), s3.is_some());
        let mut env = s3.as_ref().map(|s| s.env()).unwrap_or_default();
        env.extend_from_slice(more_env);
        let mut flags =
            vec!["--database", &url, "--artifacts", &artifacts, "--max-concurrent-jobs", "0"];
        flags.extend_from_slice(extra);
        let server = crate::Server::start_with_env(&dir.path().join("api"), &flags, &env);
        Cluster { _pg: pg, url, dir, server, s3 }
    }

    fn location(dir: &Path, bucket: bool) -> String {
        if bucket {
            format!("s3://{BUCKET}/{PREFIX}")
        } else {
            dir.join("artifacts").to_str().expect("a UTF-8 temp path").to_owned()
        }
    }

    /// The artifact store every process of the cluster shares (`--artifacts`).
    pub fn artifacts(&self) -> String {
        Self::location(self.dir.path(), self.s3.is_some())
    }

    /// The local folder worker `name` trains in: the shared folder, or with a bucket its own
    /// copy.
    pub fn local_artifacts(&self, name: &str) -> PathBuf {
        match self.s3 {
            None => self.dir.path().join("artifacts"),
            Some(_) => self.dir.path().join(format!("{name}-artifacts")),
        }
    }

    /// `ciqld worker --name NAME` on the cluster's database and artifacts, with `extra`
    /// flags; its log is [`Cluster::log`].
    pub fn worker(&self, name: &str, extra: &[&str]) -> Worker {
        self.worker_with_env(name, extra, &[])
    }

    /// As [`Cluster::worker`], with the variables `env` set too.
    pub fn worker_with_env(&self, name: &str, extra: &[&str], env: &[(String, String)]) -> Worker {
        let cache = self.local_artifacts(name);
        let mut flags: Vec<&str> = extra.to_vec();
        if self.s3.is_some() {
            flags.extend(["--artifacts-cache", cache.to_str().expect("a UTF-8 temp path")]);
        }
        Worker::start(
            &self.url,
            &self.artifacts(),
            name,
            &flags,
            &[self.s3.as_ref().map(|s| s.env()).unwrap_or_default(), env.to_vec()].concat(),
            &self.dir.path().join(format!("{name}.log")),
        )
    }

    /// What worker `name` logged so far.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("{name}.log"))).unwrap_or_default()
    }
}
