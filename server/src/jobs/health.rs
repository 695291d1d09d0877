//! A training process's health, for orchestrators: what its heartbeat last saw, written to a
//! file (`--health-file`) at every beat and read by `ciqld health --file`. A worker serves no
//! port, so gRPC health cannot speak for it; the file says what matters: that the process
//! still beats (a stopped or hung one stops writing) and that it reached the database
//! recently (claims and lease renewals are how a worker holds its jobs).
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

/// One beat, as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Beat {
    pub worker: String,
    /// When it was written, ms since the Unix epoch.
    pub at_unix_ms: u64,
    /// The last time the database answered this process (a claim or a renewal), ms since
    /// the epoch; 0 before the first answer.
    pub database_ok_unix_ms: u64,
    /// Leases held now (running jobs).
    pub leases: usize,
    pub heartbeat_seconds: f64,
    pub lease_seconds: f64,
}

/// Now, ms since the epoch.
pub fn now_unix_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// Writes `beat` to `path` whole (a temporary file renamed over it), so a reader never sees
/// half a beat.
pub fn write(path: &Path, beat: &Beat) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, serde_json::to_vec(beat).map_err(std::io::Error::other)?)?;
    std::fs::rename(&tmp, path)
}

/// Judges the beat in `path` at `now_ms`: healthy when it was written and the database
/// answered within `max_age` (default: the process's lease, the time after which other
/// workers may take its jobs). Ok: a line saying why it is healthy; Err: why not.
pub fn check(path: &Path, max_age: Option<Duration>, now_ms: u64) -> Result<String, String> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        format!("no heartbeat file {} ({e}): the worker has not beaten yet, or runs without --health-file", path.display())
    })?;
    let beat: Beat = serde_json::from_str(&text)
        .map_err(|e| format!("{} is not a heartbeat file ({e})", path.display()))?;
    let max_age = max_age.unwrap_or_else(|| Duration::from_secs_f64(beat.lease_seconds));
    let age = |ms: u64| Duration::from_millis(now_ms.saturating_sub(ms));
    let (beat_age, db_age) = (age(beat.at_unix_ms), age(beat.database_ok_unix_ms));
    if beat_age > max_age {
        return Err(format!(
            "worker {}: last heartbeat {:.1} s ago (at most {:.1} s): the process is stopped, hung or gone",
            beat.worker,
            beat_age.as_secs_f64(),
            max_age.as_secs_f64()
        ));
    }
    if beat.database_ok_unix_ms == 0 || db_age > max_age {
        return Err(format!(
            "worker {}: the database last answered {} (at most {:.1} s ago): it cannot claim jobs or renew its {} lease(s)",
            beat.worker,
            if beat.database_ok_unix_ms == 0 {
                "never".to_owned()
            } else {
                format!("{:.1} s ago", db_age.as_secs_f64())
            },
            max_age.as_secs_f64(),
            beat.leases
        ));
    }
    Ok(format!(
        "worker {}: healthy (heartbeat {:.1} s ago, database {:.1} s ago, {} lease(s) held)",
        beat.worker,
        beat_age.as_secs_f64(),
        db_age.as_secs_f64(),
        beat.leases
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_beat_is_healthy_while_fresh_and_the_database_answers() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("health.json");
        assert!(check(&path, None, 0).unwrap_err().contains("no heartbeat file"));
        let beat = Beat {
            worker: "w1".into(),
            at_unix_ms: 100_000,
            database_ok_unix_ms: 99_000,
            leases: 2,
            heartbeat_seconds: 5.0,
            lease_seconds: 30.0,
        };
        write(&path, &beat).unwrap();
        assert!(check(&path, None, 110_000).unwrap().contains("healthy"));
        // Stopped beating for longer than the lease.
        let stale = check(&path, None, 131_000).unwrap_err();
        assert!(stale.contains("last heartbeat 31.0 s ago"), "{stale}");
        assert!(check(&path, Some(Duration::from_secs(5)), 106_000).is_err());
        // Beating, but the database has not answered.
        write(&path, &Beat { database_ok_unix_ms: 60_000, ..beat.clone() }).unwrap();
        let cut_off = check(&path, None, 100_000).unwrap_err();
        assert!(cut_off.contains("database last answered 40.0 s ago"), "{cut_off}");
        write(&path, &Beat { database_ok_unix_ms: 0, ..beat }).unwrap();
        assert!(check(&path, None, 100_000).unwrap_err().contains("never"));
        std::fs::write(&path, "{").unwrap();
        assert!(check(&path, None, 100_000).unwrap_err().contains("not a heartbeat file"));
    }
}
