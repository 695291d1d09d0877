//! How trajectories are laid out in the database: little-endian float64 arrays, labels as
//! bytes, and the content hashes that make the same data stored once.
use sha2::{Digest, Sha256};

use crate::demos::robosuite_hdf5::RecordedDemo;
use crate::error::{Error, Result};

pub fn f64s_to_blob(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

pub fn blob_to_f64s(blob: &[u8], what: &str) -> Result<Vec<f64>> {
    if !blob.len().is_multiple_of(8) {
        return Err(Error::Internal(anyhow::anyhow!(
            "stored {what} is {} bytes, not whole float64s",
            blob.len()
        )));
    }
    Ok(blob.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect())
}

/// The arrays of one trajectory as stored.
pub struct Encoded {
    pub sha256: String,
    pub states: Vec<u8>,
    pub next_states: Vec<u8>,
    pub actions: Vec<u8>,
    pub rewards: Option<Vec<u8>>,
    pub labels: Option<Vec<u8>>,
}

pub fn encode(d: &RecordedDemo) -> Encoded {
    let actions: Vec<f64> = d.actions.iter().flatten().copied().collect();
    let states = f64s_to_blob(&d.states);
    let next_states = f64s_to_blob(&d.next_states);
    let actions = f64s_to_blob(&actions);
    let rewards = (!d.rewards.is_empty()).then(|| f64s_to_blob(&d.rewards));
    let labels = d.labels.as_ref().map(|l| l.iter().map(|&b| u8::from(b)).collect::<Vec<u8>>());
    let mut h = Sha256::new();
    h.update((d.len() as u64).to_le_bytes());
    h.update((d.state_dim as u64).to_le_bytes());
    for part in
        [Some(&states), Some(&next_states), Some(&actions), rewards.as_ref(), labels.as_ref()]
    {
        // A present-but-empty part and an absent one must hash differently.
        match part {
            Some(bytes) => {
                h.update([1u8]);
                h.update((bytes.len() as u64).to_le_bytes());
                h.update(bytes);
            }
            None => h.update([0u8]),
        }
    }
    Encoded { sha256: hex::encode(h.finalize()), states, next_states, actions, rewards, labels }
}

/// The identity of a dataset's content: its env and its trajectories in order.
pub fn content_sha256(env: &str, trajectory_shas: &[String]) -> String {
    let mut h = Sha256::new();
    h.update(env.as_bytes());
    h.update([0u8]);
    for s in trajectory_shas {
        h.update(s.as_bytes());
    }
    hex::encode(h.finalize())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blobs_round_trip_and_hashes_see_every_part() {
        let v = [1.5, -0.0, f64::MAX, 1e-300];
        assert_eq!(blob_to_f64s(&f64s_to_blob(&v), "x").unwrap(), v);
        assert!(blob_to_f64s(&[0u8; 7], "x").is_err());
        let d = RecordedDemo {
            name: "demo_1".into(),
            actions: vec![[0.0; 7]],
            states: vec![0.0; 3],
            next_states: vec![1.0; 3],
            state_dim: 3,
            rewards: vec![],
            model_file: None,
            labels: None,
        };
        let base = encode(&d).sha256;
        assert_eq!(
            base,
            encode(&RecordedDemo { name: "other".into(), ..d.clone() }).sha256,
            "the name is not content"
        );
        assert_ne!(base, encode(&RecordedDemo { labels: Some(vec![true]), ..d.clone() }).sha256);
        assert_ne!(base, encode(&RecordedDemo { rewards: vec![0.0], ..d.clone() }).sha256);
        assert_ne!(content_sha256("a", std::slice::from_ref(&base)), content_sha256("b", &[base]));
    }
}
