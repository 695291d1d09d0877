//! The artifact store: the jobs' checkpoints, saved runs and policies' files (`jobs/ID/...`),
//! where every process of a cluster reaches them. Two kinds (`--artifacts`):
//!
//! - A folder (the default: the data folder; with workers on other machines, a shared volume
//!   or network filesystem, the same path for all). Jobs train in it and policies load from
//!   it directly; every save is written beside and renamed ([`checkpoint::write_folder`]).
//! - An S3-compatible bucket, `s3://BUCKET[/PREFIX]`, through `object_store` (credentials,
//!   region and endpoint from the usual `AWS_*` variables). Each process works in a local
//!   copy (`root`): a job trains in its local folder, and each whole save is published as one
//!   object per saved folder, `PREFIX/jobs/ID/NAME.tar` (a tar of the folder's files), in a
//!   single PUT: a reader sees the old object or the new one, never a mix. Each object
//!   carries the sha256 of its bytes (user metadata `sha256`; the bucket checks the upload
//!   against it too, `x-amz-checksum-sha256`), and every download is checked against it. A
//!   worker that claims a job replaces its local copy by the bucket's before it resumes; the
//!   API process downloads a policy's checkpoint when its local copy is missing or differs
//!   from the policy's recorded digest.
//!
//! Only the worker holding a job's lease writes its objects. The methods block (file I/O,
//! and the bucket's calls on the runtime the store was opened on): call them off the async
//! executor.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use object_store::path::Path as Key;
use object_store::{
    Attribute, AttributeValue, Attributes, ObjectStore, ObjectStoreExt, PutOptions, PutPayload,
};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result, Storage};
use crate::learn::checkpoint::write_folder;

/// Where the artifacts live, as `--artifacts` names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    Folder(PathBuf),
    /// `s3://BUCKET[/PREFIX]`.
    Bucket {
        bucket: String,
        prefix: String,
    },
}

impl Location {
    /// A folder path, or `s3://BUCKET[/PREFIX]`.
    pub fn parse(s: &str) -> Result<Self, String> {
        if s.is_empty() {
            return Err("the artifact store is empty: give a folder or s3://BUCKET/PREFIX".into());
        }
        let Some((scheme, _)) = s.split_once("://") else {
            return Ok(Self::Folder(PathBuf::from(s)));
        };
        if scheme != "s3" {
            return Err(format!(
                "{s:?}: the artifact store is a folder or an S3-compatible bucket (s3://BUCKET/PREFIX), not {scheme}://"
            ));
        }
        let url = url::Url::parse(s).map_err(|e| format!("{s:?} is not a URL: {e}"))?;
        let bucket = url.host_str().unwrap_or_default().to_owned();
        if bucket.is_empty() {
            return Err(format!("{s:?} names no bucket (s3://BUCKET/PREFIX)"));
        }
        if !url.username().is_empty() || url.password().is_some() || url.port().is_some() {
            return Err(format!(
                "{s:?}: credentials and endpoints come from AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY and AWS_ENDPOINT_URL, not the URL"
            ));
        }
        if url.query().is_some() || url.fragment().is_some() {
            return Err(format!("{s:?}: a bucket URL has no query or fragment"));
        }
        let prefix = url.path().trim_matches('/').to_owned();
        if prefix.split('/').any(|part| part == "." || part == "..") {
            return Err(format!("{s:?}: the prefix may not hold . or .."));
        }
        Ok(Self::Bucket { bucket, prefix })
    }

    /// The location as given (for logs and messages).
    pub fn describe(&self) -> String {
        match self {
            Self::Folder(path) => path.display().to_string(),
            Self::Bucket { bucket, prefix } if prefix.is_empty() => format!("s3://{bucket}"),
            Self::Bucket { bucket, prefix } => format!("s3://{bucket}/{prefix}"),
        }
    }
}

/// The artifact store of one process. Cheap to clone.
#[derive(Clone)]
pub struct Artifacts {
    /// The folder jobs train in and policies load from: the artifact folder itself, or with a
    /// bucket this process's local copy of it.
    root: PathBuf,
    bucket: Option<Arc<Bucket>>,
}

struct Bucket {
    store: Arc<dyn ObjectStore>,
    prefix: String,
    described: String,
    runtime: tokio::runtime::Handle,
}

impl std::fmt::Debug for Artifacts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Artifacts")
            .field("root", &self.root)
            .field("bucket", &self.bucket.as_ref().map(|b| &b.described))
            .finish()
    }
}

/// The saved folders of a job this worker has published (or found in the bucket), by their
/// name in the job folder (`resume`, `screened/1000`, `best`), with the sha256 of the object.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Published(BTreeMap<String, String>);

const SHA256: &str = "sha256";
/// The run's save: published after the checkpoints it names (a worker that resumes it finds
/// them all).
const RESUME: &str = "resume";

fn unreachable(what: impl std::fmt::Display, e: impl std::fmt::Display) -> Error {
    tracing::warn!(error = %e, "{what}");
    Error::Storage(Storage::Unreachable)
}

impl Artifacts {
    /// Artifacts in a folder (created when missing).
    pub fn folder(root: impl Into<PathBuf>) -> Result<Self> {
        let root = root.into();
        std::fs::create_dir_all(&root).map_err(|e| {
            Error::io(format_args!("creating the artifact folder {}", root.display()), e)
        })?;
        Ok(Self { root, bucket: None })
    }

    /// The store at `location`; a bucket keeps its local copy in `cache` and takes its
    /// credentials, region and endpoint from the `AWS_*` environment variables. Call it
    /// inside a tokio runtime: the bucket's calls run on it.
    pub fn open(location: &Location, cache: &Path) -> anyhow::Result<Self> {
        Self::open_with(location, cache, std::env::vars())
    }

    /// The same with the `AWS_*` settings taken from `settings` (name, value) instead of the
    /// environment.
    pub fn open_with(
        location: &Location,
        cache: &Path,
        settings: impl IntoIterator<Item = (String, String)>,
    ) -> anyhow::Result<Self> {
        use anyhow::Context as _;
        let (bucket, prefix) = match location {
            Location::Folder(root) => return Ok(Self::folder(root)?),
            Location::Bucket { bucket, prefix } => (bucket, prefix),
        };
        // reqwest's rustls takes the process's crypto provider: ring, the one tonic's TLS
        // uses (rustls deprecates it for its lack of post-quantum key exchange; aws-lc-rs
        // would add a C build for the bucket's client alone).
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        let mut builder = object_store::aws::AmazonS3Builder::new();
        for (name, value) in settings {
            if let Some(key) = name.strip_prefix("AWS_").and_then(|_| {
                name.to_ascii_lowercase().parse::<object_store::aws::AmazonS3ConfigKey>().ok()
            }) {
                builder = builder.with_config(key, value);
            }
        }
        let store = builder
            .with_bucket_name(bucket)
            .with_checksum_algorithm(object_store::aws::Checksum::SHA256)
            .build()
            .with_context(|| format!("opening the artifact store {}", location.describe()))?;
        let artifacts = Self::folder(cache)?;
        Ok(Self {
            bucket: Some(Arc::new(Bucket {
                store: Arc::new(store),
                prefix: prefix.clone(),
                described: location.describe(),
                runtime: tokio::runtime::Handle::try_current()
                    .context("the artifact store is opened inside a tokio runtime")?,
            })),
            ..artifacts
        })
    }

    /// The local folder: where jobs train and policies load from.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The store, for logs: the folder, or the bucket and its local copy.
    pub fn describe(&self) -> String {
        match &self.bucket {
            None => self.root.display().to_string(),
            Some(b) => format!("{} (local copy {})", b.described, self.root.display()),
        }
    }

    /// The local folder of job `id`.
    pub fn job_dir(&self, id: i64) -> PathBuf {
        self.root.join("jobs").join(id.to_string())
    }

    /// Before a job runs here: its local folder becomes the bucket's copy (whatever an
    /// earlier attempt in this folder left is replaced). Returns what the bucket holds.
    /// Nothing to do for a folder.
    pub fn fetch_job(&self, id: i64) -> Result<Published> {
        let Some(bucket) = &self.bucket else { return Ok(Published::default()) };
        let dir = self.job_dir(id);
        let job_prefix = bucket.key(&format!("jobs/{id}"));
        let started = std::time::Instant::now();
        let listed = bucket
            .runtime
            .block_on(async {
                use tokio_stream::StreamExt as _;
                bucket.store.list(Some(&job_prefix)).collect::<Vec<_>>().await
            })
            .into_iter()
            .collect::<Result<Vec<_>, _>>();
        crate::telemetry::artifact_op("list", started, &listed);
        let listed = listed.map_err(|e| {
            unreachable(format_args!("listing job {id} in {}", bucket.described), e)
        })?;
        if dir.exists() {
            std::fs::remove_dir_all(&dir)
                .map_err(|e| Error::io(format_args!("clearing {}", dir.display()), e))?;
        }
        let mut published = Published::default();
        let job_prefix = format!("{}/", job_prefix.as_ref());
        for meta in listed {
            let Some(name) = meta
                .location
                .as_ref()
                .strip_prefix(&job_prefix)
                .and_then(|n| n.strip_suffix(".tar"))
                .filter(|n| save_name_is_valid(n))
            else {
                continue;
            };
            let sha = bucket.download(&meta.location, &dir.join(name))?;
            published.0.insert(name.to_owned(), sha);
        }
        Ok(published)
    }

    /// Publishes job `id`'s saved folders that changed since `published`, the run's save
    /// last, then removes from the bucket the folders the job no longer keeps. Call it after
    /// a whole save (the run's, or the last and best checkpoints). Nothing to do for a folder.
    pub fn publish_job(&self, id: i64, published: &mut Published) -> Result<()> {
        let Some(bucket) = &self.bucket else { return Ok(()) };
        let dir = self.job_dir(id);
        let mut saves = saved_folders(&dir)?;
        // The run's save names the screened checkpoints it keeps: they go first.
        saves.sort_by_key(|name| name == RESUME);
        for name in &saves {
            let tar = pack(&dir.join(name))?;
            let sha = hex::encode(Sha256::digest(&tar));
            if published.0.get(name) == Some(&sha) {
                continue;
            }
            bucket.upload(&bucket.key(&format!("jobs/{id}/{name}.tar")), tar, &sha)?;
            published.0.insert(name.clone(), sha);
        }
        let gone: Vec<String> =
            published.0.keys().filter(|n| !saves.contains(n)).cloned().collect();
        for name in gone {
            let key = bucket.key(&format!("jobs/{id}/{name}.tar"));
            let started = std::time::Instant::now();
            let deleted = bucket.runtime.block_on(bucket.store.delete(&key));
            crate::telemetry::artifact_op("delete", started, &deleted);
            match deleted {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => {
                    published.0.remove(&name);
                }
                Err(e) => {
                    return Err(unreachable(
                        format_args!("removing {key} from {}", bucket.described),
                        e,
                    ));
                }
            }
        }
        Ok(())
    }

    /// Once job `id` has ended (its end stored): removes the run's save, which only a resume
    /// reads (the replay buffer and the optimisers' moments, tens of MB a job), here and
    /// from the bucket. The checkpoints stay.
    pub fn drop_run_save(&self, id: i64, published: &mut Published) -> Result<()> {
        let dir = self.job_dir(id).join(RESUME);
        match std::fs::remove_dir_all(&dir) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::io(format_args!("removing {}", dir.display()), e)),
        }
        self.publish_job(id, published)
    }

    /// The local folder of the saved folder `path` (`jobs/ID/NAME`, as policies record it),
    /// downloaded from the bucket when `current` says the local copy is missing or stale.
    pub fn checkout(&self, path: &str, current: impl FnOnce(&Path) -> bool) -> Result<PathBuf> {
        let dir = self.root.join(path);
        let Some(bucket) = &self.bucket else { return Ok(dir) };
        if current(&dir) {
            return Ok(dir);
        }
        if !save_name_is_valid(path) {
            return Err(Error::FailedPrecondition(format!("{path:?} is not an artifact's path")));
        }
        bucket.download(&bucket.key(&format!("{path}.tar")), &dir)?;
        Ok(dir)
    }
}

impl Bucket {
    fn key(&self, name: &str) -> Key {
        if self.prefix.is_empty() {
            Key::from(name)
        } else {
            Key::from(format!("{}/{name}", self.prefix))
        }
    }

    /// One PUT of the whole object, with its sha256 (checked by the bucket on arrival and
    /// by every reader).
    fn upload(&self, key: &Key, bytes: Vec<u8>, sha: &str) -> Result<()> {
        let mut attributes = Attributes::new();
        attributes.insert(Attribute::Metadata(SHA256.into()), AttributeValue::from(sha.to_owned()));
        let options = PutOptions { attributes, ..PutOptions::default() };
        let (started, size) = (std::time::Instant::now(), bytes.len() as u64);
        let put = self.runtime.block_on(self.store.put_opts(key, PutPayload::from(bytes), options));
        crate::telemetry::artifact_op("put", started, &put);
        if put.is_ok() {
            metrics::counter!(crate::telemetry::ARTIFACT_PUBLISHED_BYTES).increment(size);
        }
        put.map(drop)
            .map_err(|e| unreachable(format_args!("writing {key} to {}", self.described), e))
    }

    /// Downloads `key`, checks it against its sha256, and unpacks it into `dir` (replaced
    /// whole). Returns the sha256.
    fn download(&self, key: &Key, dir: &Path) -> Result<String> {
        let what = || format!("reading {key} from {}", self.described);
        let started = std::time::Instant::now();
        let got = self.runtime.block_on(async {
            let got = self.store.get(key).await?;
            let attributes = got.attributes.clone();
            Ok::<_, object_store::Error>((got.bytes().await?, attributes))
        });
        crate::telemetry::artifact_op("get", started, &got);
        let (bytes, attributes) = got.map_err(|e| match e {
            object_store::Error::NotFound { .. } => {
                Error::NotFound(format!("{key} in the artifact store {}", self.described))
            }
            e => unreachable(what(), e),
        })?;
        let sha = hex::encode(Sha256::digest(&bytes));
        let recorded = attributes.get(&Attribute::Metadata(SHA256.into())).map(|v| v.as_ref());
        if recorded != Some(sha.as_str()) {
            return Err(Error::FailedPrecondition(format!(
                "{key} in the artifact store {} does not match its recorded sha256 ({} recorded, {sha} read): refusing it",
                self.described,
                recorded.unwrap_or("none")
            )));
        }
        if let Some(parent) = dir.parent() {
            std::fs::create_dir_all(parent)
                .map_err(|e| Error::io(format_args!("creating {}", parent.display()), e))?;
        }
        write_folder(dir, "the artifact", |partial| unpack(&bytes, partial, key))?;
        Ok(sha)
    }
}

/// `resume`, `best`, `screened/1000`: one or two plain names, no `.partial`.
fn save_name_is_valid(name: &str) -> bool {
    let parts: Vec<&str> = name.split('/').collect();
    !parts.is_empty()
        && parts.iter().all(|p| {
            !p.is_empty()
                && *p != "."
                && *p != ".."
                && !p.ends_with(".partial")
                && p.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
        })
}

/// The saved folders in a job folder: those holding files, at most two levels down
/// (`best`, `screened/1000`), half-written ones (`.partial`) left out; sorted.
fn saved_folders(dir: &Path) -> Result<Vec<String>> {
    fn walk(dir: &Path, name: &str, depth: usize, out: &mut Vec<String>) -> Result<()> {
        let entries = match std::fs::read_dir(dir) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(Error::io(format_args!("reading {}", dir.display()), e)),
        };
        let mut has_files = false;
        for entry in entries {
            let entry =
                entry.map_err(|e| Error::io(format_args!("reading {}", dir.display()), e))?;
            let file_name = entry.file_name().to_string_lossy().into_owned();
            let kind = entry.file_type().map_err(|e| Error::io("reading a file type", e))?;
            if kind.is_file() {
                has_files = true;
            } else if kind.is_dir() && depth < 2 {
                let child = if name.is_empty() { file_name } else { format!("{name}/{file_name}") };
                if save_name_is_valid(&child) {
                    walk(&entry.path(), &child, depth + 1, out)?;
                }
            }
        }
        if has_files && !name.is_empty() {
            out.push(name.to_owned());
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, "", 0, &mut out)?;
    out.sort();
    Ok(out)
}

/// A tar of the folder's files, in name order, with fixed modes and times (the same files
/// make the same bytes).
fn pack(dir: &Path) -> Result<Vec<u8>> {
    let err = |e: std::io::Error| Error::io(format_args!("packing {}", dir.display()), e);
    let mut names: Vec<(String, PathBuf)> = std::fs::read_dir(dir)
        .map_err(err)?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .map(|e| (e.file_name().to_string_lossy().into_owned(), e.path()))
        .collect();
    names.sort();
    let mut tar = tar::Builder::new(Vec::new());
    for (name, path) in names {
        let data = std::fs::read(&path).map_err(err)?;
        let mut header = tar::Header::new_gnu();
        header.set_size(data.len() as u64);
        header.set_mode(0o644);
        header.set_mtime(0);
        header.set_entry_type(tar::EntryType::Regular);
        tar.append_data(&mut header, &name, data.as_slice()).map_err(err)?;
    }
    tar.into_inner().map_err(err)
}

/// Unpacks a tar that [`pack`] made into `dir`: plain files with plain names only.
fn unpack(bytes: &[u8], dir: &Path, key: &Key) -> Result<()> {
    let bad = |why: String| {
        Error::FailedPrecondition(format!(
            "{key} in the artifact store is not a saved folder: {why}"
        ))
    };
    let mut archive = tar::Archive::new(bytes);
    for entry in archive.entries().map_err(|e| bad(e.to_string()))? {
        let mut entry = entry.map_err(|e| bad(e.to_string()))?;
        let name = entry.path().map_err(|e| bad(e.to_string()))?.to_string_lossy().into_owned();
        if entry.header().entry_type() != tar::EntryType::Regular
            || name.contains('/')
            || !save_name_is_valid(&name)
        {
            return Err(bad(format!("it holds {name:?}")));
        }
        let path = dir.join(&name);
        let mut file = std::fs::File::create(&path)
            .map_err(|e| Error::io(format_args!("writing {}", path.display()), e))?;
        std::io::copy(&mut entry, &mut file)
            .map_err(|e| Error::io(format_args!("writing {}", path.display()), e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_parse_as_folders_or_buckets_and_name_what_is_wrong() {
        assert_eq!(Location::parse("/srv/ciql").unwrap(), Location::Folder("/srv/ciql".into()));
        assert_eq!(Location::parse("rel/dir").unwrap(), Location::Folder("rel/dir".into()));
        assert_eq!(
            Location::parse("s3://lab-ciql/runs/2026/").unwrap(),
            Location::Bucket { bucket: "lab-ciql".into(), prefix: "runs/2026".into() }
        );
        let bare = Location::parse("s3://lab-ciql").unwrap();
        assert_eq!(bare, Location::Bucket { bucket: "lab-ciql".into(), prefix: String::new() });
        assert_eq!(bare.describe(), "s3://lab-ciql");
        assert_eq!(Location::parse("s3://b/p").unwrap().describe(), "s3://b/p");
        for (bad, says) in [
            ("", "empty"),
            ("gs://bucket/x", "not gs://"),
            ("s3:///x", "names no bucket"),
            ("s3://key:secret@bucket/x", "AWS_ACCESS_KEY_ID"),
            ("s3://bucket:9000/x", "AWS_ENDPOINT_URL"),
            ("s3://bucket/x?versionId=3", "no query"),
        ] {
            let err = Location::parse(bad).unwrap_err();
            assert!(err.contains(says), "{bad}: {err}");
        }
    }

    #[test]
    fn a_packed_folder_unpacks_to_the_same_files_and_packs_to_the_same_bytes() {
        let tmp = tempfile::tempdir().unwrap();
        let src = tmp.path().join("best");
        std::fs::create_dir_all(&src).unwrap();
        std::fs::write(src.join("manifest.json"), b"{\"updates\": 3}").unwrap();
        std::fs::write(src.join("actor.safetensors"), vec![7u8; 70_000]).unwrap();
        let tar = pack(&src).unwrap();
        assert_eq!(pack(&src).unwrap(), tar, "packing is deterministic");
        let dst = tmp.path().join("copy");
        std::fs::create_dir_all(&dst).unwrap();
        unpack(&tar, &dst, &Key::from("jobs/1/best.tar")).unwrap();
        for name in ["manifest.json", "actor.safetensors"] {
            assert_eq!(
                std::fs::read(dst.join(name)).unwrap(),
                std::fs::read(src.join(name)).unwrap()
            );
        }
        assert_eq!(pack(&dst).unwrap(), tar);
    }

    #[test]
    fn an_archive_with_paths_or_links_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        for name in ["../escape", "sub/file", ".."] {
            let mut tar = tar::Builder::new(Vec::new());
            let mut header = tar::Header::new_gnu();
            header.set_size(1);
            header.set_mode(0o644);
            header.set_entry_type(tar::EntryType::Regular);
            // `append_data` refuses `..`; write the name into the header as a hostile
            // archive would.
            header.as_old_mut().name[..name.len()].copy_from_slice(name.as_bytes());
            header.set_cksum();
            tar.append(&header, &b"x"[..]).unwrap();
            let bytes = tar.into_inner().unwrap();
            let err = unpack(&bytes, tmp.path(), &Key::from("jobs/1/x.tar")).unwrap_err();
            assert!(err.to_string().contains("is not a saved folder"), "{name}: {err}");
        }
        assert!(!tmp.path().parent().unwrap().join("escape").exists());
    }

    #[test]
    fn a_job_folders_saves_are_its_folders_with_files_without_partials() {
        let tmp = tempfile::tempdir().unwrap();
        let job = tmp.path();
        for dir in [
            "resume",
            "best",
            "screened/1000",
            "screened/2000",
            "best.partial",
            "screened/3000.partial",
            "empty",
        ] {
            std::fs::create_dir_all(job.join(dir)).unwrap();
            if dir != "empty" {
                std::fs::write(job.join(dir).join("f"), b"1").unwrap();
            }
        }
        assert_eq!(
            saved_folders(job).unwrap(),
            ["best", "resume", "screened/1000", "screened/2000"]
        );
        assert_eq!(saved_folders(&job.join("missing")).unwrap(), Vec::<String>::new());
        assert!(save_name_is_valid("screened/1000"));
        for bad in ["", "a/../b", "best.partial", "x//y", "sp ace", "/abs"] {
            assert!(!save_name_is_valid(bad), "{bad}");
        }
    }
    /// A bucket store over the test S3 server, its local copy in `cache`.
    fn bucket(s3: &ciql_tests::s3::S3, cache: &Path, secret: Option<&str>) -> Artifacts {
        let mut env = s3.env();
        if let Some(secret) = secret {
            env.retain(|(k, _)| k != "AWS_SECRET_ACCESS_KEY");
            env.push(("AWS_SECRET_ACCESS_KEY".into(), secret.into()));
        }
        let location = Location::parse("s3://ciql/lab").unwrap();
        Artifacts::open_with(&location, cache, env).unwrap()
    }

    fn save(dir: &Path, files: &[(&str, &[u8])]) {
        std::fs::create_dir_all(dir).unwrap();
        for (name, data) in files {
            std::fs::write(dir.join(name), data).unwrap();
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_bucket_holds_each_save_once_drops_pruned_ones_and_fetches_them_back_whole() {
        let s3 = ciql_tests::s3::S3::start(&["ciql"]);
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) =
            (bucket(&s3, &tmp.path().join("a"), None), bucket(&s3, &tmp.path().join("b"), None));
        let keys = |s3: &ciql_tests::s3::S3| s3.keys("ciql", "lab/jobs/7/");
        let s3 = tokio::task::spawn_blocking(move || {
            let job = a.job_dir(7);
            save(
                &job.join("resume"),
                &[("run.json", b"{\"step\": 1000}"), ("tensors.safetensors", &[1; 5000])],
            );
            save(
                &job.join("screened/1000"),
                &[("manifest.json", b"{}"), ("actor.safetensors", &[2; 300])],
            );
            save(
                &job.join("screened/2000"),
                &[("manifest.json", b"{}"), ("actor.safetensors", &[3; 300])],
            );
            save(&job.join("best.partial"), &[("manifest.json", b"half")]);
            let mut published = Published::default();
            a.publish_job(7, &mut published).unwrap();
            assert_eq!(
                keys(&s3),
                [
                    "lab/jobs/7/resume.tar",
                    "lab/jobs/7/screened/1000.tar",
                    "lab/jobs/7/screened/2000.tar"
                ]
            );
            let first = published.clone();
            // Nothing changed: nothing is written again.
            let written = std::fs::metadata(s3.object_file("ciql", "lab/jobs/7/screened/2000.tar"))
                .unwrap()
                .modified()
                .unwrap();
            a.publish_job(7, &mut published).unwrap();
            assert_eq!(published, first);
            // The next save: a checkpoint pruned, the run moved on.
            std::fs::remove_dir_all(job.join("screened/1000")).unwrap();
            save(&job.join("resume"), &[("run.json", b"{\"step\": 2000}")]);
            a.publish_job(7, &mut published).unwrap();
            assert_eq!(keys(&s3), ["lab/jobs/7/resume.tar", "lab/jobs/7/screened/2000.tar"]);
            assert_ne!(published.0["resume"], first.0["resume"]);
            let same = std::fs::metadata(s3.object_file("ciql", "lab/jobs/7/screened/2000.tar"))
                .unwrap()
                .modified()
                .unwrap();
            assert_eq!(same, written, "an unchanged save is not uploaded again");

            // Another machine's copy: stale leftovers replaced by the bucket's saves.
            save(&b.job_dir(7).join("screened/1000"), &[("manifest.json", b"old")]);
            let fetched = b.fetch_job(7).unwrap();
            assert_eq!(fetched, published);
            assert_eq!(saved_folders(&b.job_dir(7)).unwrap(), ["resume", "screened/2000"]);
            for f in
                ["resume/run.json", "resume/tensors.safetensors", "screened/2000/actor.safetensors"]
            {
                assert_eq!(
                    std::fs::read(b.job_dir(7).join(f)).unwrap(),
                    std::fs::read(job.join(f)).unwrap()
                );
            }
            // A checkpoint checked out where the local copy is stale; kept where current.
            std::fs::write(b.job_dir(7).join("screened/2000/manifest.json"), b"changed").unwrap();
            let dir = b.checkout("jobs/7/screened/2000", |_| true).unwrap();
            assert_eq!(std::fs::read(dir.join("manifest.json")).unwrap(), b"changed");
            let dir = b.checkout("jobs/7/screened/2000", |_| false).unwrap();
            assert_eq!(std::fs::read(dir.join("manifest.json")).unwrap(), b"{}");
            let missing = b.checkout("jobs/7/best", |_| false).unwrap_err();
            assert!(matches!(missing, Error::NotFound(_)), "{missing}");
            // A job the bucket has nothing of: an empty folder.
            assert_eq!(b.fetch_job(8).unwrap(), Published::default());
            // The job ended: its run's save leaves both copies, its checkpoints stay.
            a.drop_run_save(7, &mut published).unwrap();
            assert_eq!(keys(&s3), ["lab/jobs/7/screened/2000.tar"]);
            assert_eq!(saved_folders(&job).unwrap(), ["screened/2000"]);
            assert_eq!(published.0.keys().collect::<Vec<_>>(), ["screened/2000"]);
            a.drop_run_save(7, &mut published).unwrap();
            s3
        })
        .await
        .unwrap();

        // Wrong credentials: the store refuses, and the job is not the one to blame.
        let wrong = bucket(&s3, &tmp.path().join("c"), Some("not-the-secret"));
        let refused = tokio::task::spawn_blocking(move || wrong.fetch_job(7)).await.unwrap();
        assert!(matches!(refused, Err(Error::Storage(Storage::Unreachable))), "{refused:?}");
    }

    #[test]
    fn a_folder_store_trains_and_serves_in_place() {
        let tmp = tempfile::tempdir().unwrap();
        let folder = Artifacts::folder(tmp.path().join("shared")).unwrap();
        assert_eq!(folder.job_dir(3), tmp.path().join("shared/jobs/3"));
        assert_eq!(folder.fetch_job(3).unwrap(), Published::default());
        let mut published = Published::default();
        save(&folder.job_dir(3).join("last"), &[("manifest.json", b"{}")]);
        folder.publish_job(3, &mut published).unwrap();
        assert_eq!(published, Published::default());
        save(&folder.job_dir(3).join("resume"), &[("run.json", b"{}")]);
        folder.drop_run_save(3, &mut published).unwrap();
        assert_eq!(saved_folders(&folder.job_dir(3)).unwrap(), ["last"]);
        let dir = folder.checkout("jobs/3/last", |_| panic!("a folder is always current")).unwrap();
        assert_eq!(dir, tmp.path().join("shared/jobs/3/last"));
        assert!(dir.join("manifest.json").exists());
    }
}
