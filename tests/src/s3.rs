//! A real S3-compatible server for the tests: s3s-fs (each bucket a folder, each object a
//! file) behind s3s's S3 protocol, signature checks on, on a free 127.0.0.1 port, run on a
//! thread of its own in the test process. ciqld's processes reach it over HTTP as they would
//! reach any S3 endpoint, through the `AWS_*` variables [`S3::env`] gives.
use std::path::{Path, PathBuf};

use hyper_util::rt::{TokioExecutor, TokioIo};
use hyper_util::server::conn::auto::Builder as ConnBuilder;

/// The access key and secret the server accepts.
const ACCESS_KEY: &str = "ciql-test";
const SECRET_KEY: &str = "ciql-test-secret-key";

/// The server; stops when dropped.
pub struct S3 {
    dir: tempfile::TempDir,
    port: u16,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl S3 {
    /// Starts the server with the buckets `buckets` (empty).
    pub fn start(buckets: &[&str]) -> S3 {
        let dir = tempfile::tempdir().expect("a temp folder");
        for bucket in buckets {
            std::fs::create_dir_all(dir.path().join(bucket)).expect("creating a bucket");
        }
        let root = dir.path().to_owned();
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("binding a free port");
        let port = listener.local_addr().expect("a bound address").port();
        listener.set_nonblocking(true).expect("a non-blocking listener");
        let (stop, stopped) = tokio::sync::oneshot::channel();
        let thread = std::thread::Builder::new()
            .name("s3s-fs".into())
            .spawn(move || serve(&root, listener, stopped))
            .expect("spawning the S3 server's thread");
        S3 { dir, port, stop: Some(stop), thread: Some(thread) }
    }

    /// Stops serving (the port closes; its objects stay): an outage of the bucket.
    pub fn stop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }

    /// Serves again after [`S3::stop`], on the same port and objects.
    pub fn restart(&mut self) {
        if self.thread.is_some() {
            return;
        }
        let listener = std::net::TcpListener::bind(("127.0.0.1", self.port))
            .expect("binding the bucket's port again");
        listener.set_nonblocking(true).expect("a non-blocking listener");
        let root = self.dir.path().to_owned();
        let (stop, stopped) = tokio::sync::oneshot::channel();
        let thread = std::thread::Builder::new()
            .name("s3s-fs".into())
            .spawn(move || serve(&root, listener, stopped))
            .expect("spawning the S3 server's thread");
        (self.stop, self.thread) = (Some(stop), Some(thread));
    }

    /// `http://127.0.0.1:PORT`.
    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// The variables a process needs to reach the server (as for any S3 endpoint).
    pub fn env(&self) -> Vec<(String, String)> {
        [
            ("AWS_ENDPOINT_URL", self.endpoint()),
            ("AWS_ACCESS_KEY_ID", ACCESS_KEY.to_owned()),
            ("AWS_SECRET_ACCESS_KEY", SECRET_KEY.to_owned()),
            ("AWS_REGION", "us-east-1".to_owned()),
            ("AWS_ALLOW_HTTP", "true".to_owned()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect()
    }

    /// The keys under `prefix` in `bucket`, sorted (read from the server's own folder).
    pub fn keys(&self, bucket: &str, prefix: &str) -> Vec<String> {
        fn walk(dir: &Path, base: &Path, out: &mut Vec<String>) {
            let Ok(entries) = std::fs::read_dir(dir) else { return };
            for entry in entries.flatten() {
                let path = entry.path();
                if path.is_dir() {
                    walk(&path, base, out);
                } else {
                    let key =
                        path.strip_prefix(base).expect("inside").to_string_lossy().into_owned();
                    // s3s-fs keeps its own bookkeeping beside the objects.
                    if !key.split('/').any(|p| p.starts_with(".")) {
                        out.push(key);
                    }
                }
            }
        }
        let base = self.dir.path().join(bucket);
        let mut keys = Vec::new();
        walk(&base, &base, &mut keys);
        keys.retain(|k| k.starts_with(prefix));
        keys.sort();
        keys
    }

    /// The file of object `key` in `bucket` (to damage it, in a test).
    pub fn object_file(&self, bucket: &str, key: &str) -> PathBuf {
        self.dir.path().join(bucket).join(key)
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn serve(
    root: &Path,
    listener: std::net::TcpListener,
    stopped: tokio::sync::oneshot::Receiver<()>,
) {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("the S3 server's runtime");
    runtime.block_on(async move {
        let fs = s3s_fs::FileSystem::new(root).expect("s3s-fs over the temp folder");
        let service = {
            let mut builder = s3s::service::S3ServiceBuilder::new(fs);
            builder.set_auth(s3s::auth::SimpleAuth::from_single(ACCESS_KEY, SECRET_KEY));
            builder.build()
        };
        let listener = tokio::net::TcpListener::from_std(listener).expect("a tokio listener");
        let http = ConnBuilder::new(TokioExecutor::new());
        let mut stopped = std::pin::pin!(stopped);
        loop {
            let socket = tokio::select! {
                accepted = listener.accept() => match accepted {
                    Ok((socket, _)) => socket,
                    Err(_) => continue,
                },
                _ = &mut stopped => break,
            };
            let conn = http.serve_connection(TokioIo::new(socket), service.clone()).into_owned();
            tokio::spawn(async move {
                let _ = conn.await;
            });
        }
    });
}
