//! Reading HDF5 files that strangers send. A few-MB file can declare arrays of millions of
//! rows (chunked, compressed, or never written), so every dataset's type, rank, shape and
//! chunk size is checked against what the layout expects *before* it is read, and the file
//! is read on demand (streaming), never whole. What passes the checks is small by
//! construction: at most `max_trajectory_length` rows of at most [`MAX_WIDTH`] numbers.
use std::path::Path;

use hdf5_pure::{AttrValue, DType, Dataset, File, Group};

use super::dataset::Limits;
use crate::error::{Error, Result};

/// Numbers per row of any array (observation keys, states), at most. robosuite's Lift
/// observation has 50, its MuJoCo state 40; the largest robosuite scenes stay well below.
pub const MAX_WIDTH: usize = 512;

/// Bytes of one stored chunk, at most: reading a dataset decompresses a chunk at a time.
const MAX_CHUNK_BYTES: u64 = 64 << 20;

/// Bytes that reading one object's attributes may fetch from the file, at most. The
/// attributes ciql parses (robosuite's `env`, `env_args`, a demo's `model_file`) are a few
/// KB to a few hundred KB; a file whose attributes hold more is refused before the excess
/// is read (hdf5-pure reads every attribute of an object at once, so a large attribute we
/// would not parse cannot be skipped, only refused).
pub const MAX_ATTRIBUTE_BYTES: u64 = 4 << 20;

thread_local! {
    /// Bytes the attribute read running on this thread may still fetch (None: no attribute
    /// read is running), and whether it asked for more.
    static ATTRIBUTE_BUDGET: std::cell::Cell<(Option<u64>, bool)> =
        const { std::cell::Cell::new((None, false)) };
}

/// The file as hdf5-pure's source, with positioned reads: every read is charged to the
/// attribute budget while [`attrs`] runs on the reading thread, and refused, before its
/// buffer is allocated, once it would pass it.
struct Metered {
    file: std::fs::File,
    len: u64,
}

impl Metered {
    fn charge(len: u64) -> std::result::Result<(), hdf5_pure::FormatError> {
        ATTRIBUTE_BUDGET.with(|b| match b.get() {
            (None, _) => Ok(()),
            (Some(left), _) if len <= left => {
                b.set((Some(left - len), false));
                Ok(())
            }
            (Some(left), _) => {
                b.set((Some(left), true));
                Err(hdf5_pure::FormatError::Source(format!(
                    "attribute data over {} MiB",
                    MAX_ATTRIBUTE_BYTES >> 20
                )))
            }
        })
    }
}

impl hdf5_pure::Source for Metered {
    fn len(&self) -> u64 {
        self.len
    }

    fn read_at(
        &self,
        offset: u64,
        buf: &mut [u8],
    ) -> std::result::Result<(), hdf5_pure::FormatError> {
        use std::os::unix::fs::FileExt as _;
        Self::charge(buf.len() as u64)?;
        self.file.read_exact_at(buf, offset).map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                hdf5_pure::FormatError::UnexpectedEof {
                    expected: usize::try_from(offset.saturating_add(buf.len() as u64))
                        .unwrap_or(usize::MAX),
                    available: usize::try_from(self.len).unwrap_or(usize::MAX),
                }
            } else {
                hdf5_pure::FormatError::Source(e.to_string())
            }
        })
    }

    fn read_exact_at(
        &self,
        offset: u64,
        len: usize,
    ) -> std::result::Result<Vec<u8>, hdf5_pure::FormatError> {
        // Charged before the buffer exists (read_at charges nothing more for it).
        Self::charge(len as u64)?;
        let end = offset
            .checked_add(len as u64)
            .ok_or(hdf5_pure::FormatError::OffsetOverflow { offset, length: len as u64 })?;
        if end > self.len {
            return Err(hdf5_pure::FormatError::UnexpectedEof {
                expected: usize::try_from(end).unwrap_or(usize::MAX),
                available: usize::try_from(self.len).unwrap_or(usize::MAX),
            });
        }
        let mut buf = vec![0u8; len];
        let budget = ATTRIBUTE_BUDGET.with(|b| b.replace((None, false)));
        let read = self.read_at(offset, &mut buf);
        ATTRIBUTE_BUDGET.with(|b| b.set(budget));
        read.map(|()| buf)
    }
}

/// Opens `path` for reads on demand (metadata and chunks fetched as needed).
pub fn open(path: &Path) -> Result<File> {
    let unreadable = |e: &dyn std::fmt::Display| invalid(format!("not a readable HDF5 file ({e})"));
    let file = std::fs::File::open(path).map_err(|e| unreadable(&e))?;
    let len = file.metadata().map_err(|e| unreadable(&e))?.len();
    File::from_source(Metered { file, len }).map_err(|e| unreadable(&e))
}

/// The attributes of `group` (called `key` in errors), refused with RESOURCE_EXHAUSTED when
/// reading them would fetch more than [`MAX_ATTRIBUTE_BYTES`] (nothing past the limit is
/// read). Attributes that do not decode are left out, as hdf5-pure leaves them.
pub fn attrs(group: &Group, key: &str) -> Result<std::collections::HashMap<String, AttrValue>> {
    struct Reset;
    impl Drop for Reset {
        fn drop(&mut self) {
            ATTRIBUTE_BUDGET.with(|b| b.set((None, false)));
        }
    }
    ATTRIBUTE_BUDGET.with(|b| b.set((Some(MAX_ATTRIBUTE_BYTES), false)));
    let _reset = Reset;
    let read = group.attrs();
    let (_, over) = ATTRIBUTE_BUDGET.with(std::cell::Cell::get);
    if over {
        return Err(Error::ResourceExhausted(format!(
            "file: {key}: its attributes hold over {} MiB; ciql reads env, env_args and model_file (a few KB each) and refuses larger attribute data",
            MAX_ATTRIBUTE_BYTES >> 20
        )));
    }
    read.map_err(|e| invalid(format!("{key}: unreadable attributes ({e})")))
}

/// [`attrs`], with attributes that cannot be read at all taken as none (those ciql reads
/// there are optional); over the limit is still refused.
pub fn optional_attrs(
    group: &Group,
    key: &str,
) -> Result<std::collections::HashMap<String, AttrValue>> {
    match attrs(group, key) {
        Err(e @ Error::ResourceExhausted(_)) => Err(e),
        read => Ok(read.unwrap_or_default()),
    }
}

pub fn invalid(reason: impl Into<String>) -> Error {
    Error::invalid("file", reason)
}

/// The rows a dataset must have.
#[derive(Debug, Clone, Copy)]
pub enum Rows {
    /// Exactly this many (an array beside the actions).
    Exactly(usize),
    /// Any number up to this (the actions, which set the trajectory's length).
    AtMost(usize),
}

/// The numbers per row a dataset must have.
#[derive(Debug, Clone, Copy)]
pub enum Width {
    Exactly(usize),
    AtMost(usize),
}

/// What a dataset must look like: rank 1 (`[rows]`, width 1) or rank 2 (`[rows, width]`).
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    pub rows: Rows,
    pub width: Width,
    /// A `[rows]` array is accepted as `[rows, 1]` (rewards, labels, dones).
    pub vector: bool,
}

/// Checks dataset `key` against `shape` without reading it; returns (rows, width).
pub fn check(ds: &Dataset, key: &str, shape: Shape) -> Result<(usize, usize)> {
    let dims = ds.shape().map_err(|e| invalid(format!("{key}: unreadable shape ({e})")))?;
    let (rows, width) = match (dims.as_slice(), shape.vector) {
        ([rows], true) => (*rows, 1),
        ([rows, width], _) => (*rows, *width),
        (other, _) => {
            let want = if shape.vector { "[T] or [T, 1]" } else { "[T, N]" };
            return Err(invalid(format!("{key}: an array of shape {other:?}, expected {want}")));
        }
    };
    match ds.dtype() {
        Ok(
            DType::F32
            | DType::F64
            | DType::I8
            | DType::I16
            | DType::I32
            | DType::I64
            | DType::U8
            | DType::U16
            | DType::U32
            | DType::U64,
        ) => {}
        Ok(other) => {
            return Err(invalid(format!("{key}: elements of type {other}, expected numbers")));
        }
        Err(e) => return Err(invalid(format!("{key}: unreadable type ({e})"))),
    }
    let rows_ok = match shape.rows {
        Rows::Exactly(n) => rows == n as u64,
        Rows::AtMost(n) => rows <= n as u64,
    };
    if !rows_ok {
        let want = match shape.rows {
            Rows::Exactly(n) => format!("{n} (one per action)"),
            Rows::AtMost(n) => format!("at most {n} (the longest trajectory accepted)"),
        };
        return Err(match shape.rows {
            Rows::AtMost(_) => {
                Error::ResourceExhausted(format!("{key}: {rows} rows, expected {want}"))
            }
            Rows::Exactly(_) => invalid(format!("{key}: {rows} rows, expected {want}")),
        });
    }
    let width_ok = match shape.width {
        Width::Exactly(n) => width == n as u64,
        Width::AtMost(n) => (1..=n as u64).contains(&width),
    };
    if !width_ok {
        let want = match shape.width {
            Width::Exactly(n) => format!("{n}"),
            Width::AtMost(n) => format!("1 to {n}"),
        };
        return Err(invalid(format!("{key}: {width} numbers per row, expected {want}")));
    }
    if let Ok(Some(chunk)) = ds.chunk_shape() {
        let element = ds.element_size().unwrap_or(8).max(1);
        let bytes = chunk.iter().try_fold(element, |acc, &d| acc.checked_mul(d.max(1)));
        if bytes.is_none_or(|b| b > MAX_CHUNK_BYTES) {
            return Err(invalid(format!(
                "{key}: chunks of shape {chunk:?}, over {} MiB each",
                MAX_CHUNK_BYTES >> 20
            )));
        }
    }
    Ok((rows as usize, width as usize))
}

/// Checks dataset `name` of `group` against `shape`, then reads it as float64; errors call
/// it `key` (its path in the file). Returns (values, rows, width).
pub fn read(
    group: &Group,
    name: &str,
    key: &str,
    shape: Shape,
) -> Result<(Vec<f64>, usize, usize)> {
    let ds = group.dataset(name).map_err(|_| invalid(format!("{key} is missing")))?;
    let (rows, width) = check(&ds, key, shape)?;
    let values = ds.read_f64().map_err(|e| invalid(format!("{key}: unreadable ({e})")))?;
    if values.len() != rows * width {
        return Err(invalid(format!(
            "{key}: {} numbers read for a [{rows}, {width}] array",
            values.len()
        )));
    }
    Ok((values, rows, width))
}

/// Like [`read`], but `None` when the group has no dataset `name`.
pub fn read_optional(
    group: &Group,
    name: &str,
    key: &str,
    shape: Shape,
) -> Result<Option<Vec<f64>>> {
    match group.dataset(name) {
        Ok(_) => read(group, name, key, shape).map(|(v, _, _)| Some(v)),
        Err(_) => Ok(None),
    }
}

/// The `data` group and its `demo_N` groups, in natural order (demo_2 before demo_10).
/// The groups are listed once, with their handles, so that a file of many demos reads in
/// time linear in their number (a path lookup per demo searches `data` each time).
pub fn demos(file: &File) -> Result<(Group, Vec<(String, Group)>)> {
    let data = file
        .root()
        .group("data")
        .map_err(|_| invalid("no group `data` (not robosuite's or robomimic's layout)"))?;
    let mut groups: Vec<(String, Group)> = data
        .iter_groups()
        .map_err(|e| invalid(format!("data: unreadable ({e})")))?
        .filter(|(n, _)| n.starts_with("demo_"))
        .collect();
    groups.sort_by_cached_key(|(n, _)| {
        (n.trim_start_matches("demo_").parse::<u64>().unwrap_or(u64::MAX), n.clone())
    });
    Ok((data, groups))
}

/// What a file has declared so far, against the limits: asked before each demo's arrays
/// are read, it refuses a file past them, and stops the read when `stop` says so.
pub struct Tally<'a> {
    limits: &'a Limits,
    stop: &'a dyn Fn() -> bool,
    demos: usize,
    transitions: usize,
}

impl<'a> Tally<'a> {
    /// Starts the count for a file of `demos` demos (refused at once when too many).
    pub fn new(limits: &'a Limits, stop: &'a dyn Fn() -> bool, demos: usize) -> Result<Self> {
        limits.check_size(demos, 0)?;
        Ok(Self { limits, stop, demos: 0, transitions: 0 })
    }

    /// Reads the next demo's `actions` (`[T, width]`, T within the longest trajectory) after
    /// the checks, counting its T against the dataset's limits.
    pub fn actions(&mut self, group: &Group, key: &str, width: usize) -> Result<(Vec<f64>, usize)> {
        if (self.stop)() {
            return Err(Error::Cancelled);
        }
        let ds = group.dataset("actions").map_err(|_| invalid(format!("{key} is missing")))?;
        let (t, _) = check(
            &ds,
            key,
            Shape {
                rows: Rows::AtMost(self.limits.max_trajectory_length),
                width: Width::Exactly(width),
                vector: false,
            },
        )?;
        self.demos += 1;
        self.transitions = self.transitions.saturating_add(t);
        self.limits.check_size(self.demos, self.transitions)?;
        let (values, _, _) = read(
            group,
            "actions",
            key,
            Shape { rows: Rows::Exactly(t), width: Width::Exactly(width), vector: false },
        )?;
        Ok((values, t))
    }
}
