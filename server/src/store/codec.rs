//! How trajectories are laid out in the database: little-endian float64 arrays, labels as
//! bytes, and the content hashes that make the same data stored once.
use sha2::{Digest, Sha256};

use crate::demos::Trajectory;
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

/// The arrays of one trajectory as stored: its T + 1 observations (the states, then the
/// state after the last action), not states and next states (which repeat all but one row).
pub struct Encoded {
    pub sha256: String,
    pub observations: Vec<u8>,
    pub actions: Vec<u8>,
    pub rewards: Option<Vec<u8>>,
    pub labels: Option<Vec<u8>>,
}

/// Encodes `d` (whose next states are its states shifted by one: every trajectory but one
/// stored before 0006 that jumped). The content hash is over the states and the next states
/// as they were stored before 0006, so content stored then and now is one.
pub fn encode(d: &Trajectory) -> Result<Encoded> {
    if d.is_empty() || !d.is_continuous() {
        return Err(Error::Internal(anyhow::anyhow!(
            "{}: next states that are not the states shifted by one reached the store",
            d.name
        )));
    }
    let n = d.state_dim();
    let actions: Vec<f64> = d.actions().iter().flatten().copied().collect();
    let observations = f64s_to_blob(d.observations());
    let actions = f64s_to_blob(&actions);
    let rewards = (!d.rewards.is_empty()).then(|| f64s_to_blob(&d.rewards));
    let labels = d.labels.as_ref().map(|l| l.iter().map(|&b| u8::from(b)).collect::<Vec<u8>>());
    let mut h = Sha256::new();
    h.update((d.len() as u64).to_le_bytes());
    h.update((n as u64).to_le_bytes());
    // The states (all rows but the last), then the next states (all but the first).
    hash_part(&mut h, Some(&[&observations[..d.len() * n * 8]]));
    hash_part(&mut h, Some(&[&observations[n * 8..]]));
    hash_part(&mut h, Some(&[&actions]));
    match &rewards {
        Some(r) => hash_part(&mut h, Some(&[r])),
        None => hash_part(&mut h, None),
    }
    match &labels {
        Some(l) => hash_part(&mut h, Some(&[l])),
        None => hash_part(&mut h, None),
    }
    Ok(Encoded { sha256: hex::encode(h.finalize()), observations, actions, rewards, labels })
}

/// One part of a trajectory's hash, given as the pieces of its bytes: a present-but-empty
/// part and an absent one hash differently.
fn hash_part(h: &mut Sha256, pieces: Option<&[&[u8]]>) {
    match pieces {
        Some(pieces) => {
            h.update([1u8]);
            h.update((pieces.iter().map(|p| p.len()).sum::<usize>() as u64).to_le_bytes());
            for p in pieces {
                h.update(p);
            }
        }
        None => h.update([0u8]),
    }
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
        let d =
            Trajectory::new("demo_1".into(), vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0], 3, vec![[0.0; 7]])
                .unwrap();
        let base = encode(&d).unwrap().sha256;
        let mut renamed = d.clone();
        renamed.name = "other".into();
        assert_eq!(base, encode(&renamed).unwrap().sha256, "the name is not content");
        assert_ne!(base, encode(&d.clone().with_labels(Some(vec![true]))).unwrap().sha256);
        assert_ne!(base, encode(&d.clone().with_rewards(vec![0.0])).unwrap().sha256);
        assert_ne!(content_sha256("a", std::slice::from_ref(&base)), content_sha256("b", &[base]));
    }

    /// The hash as ciqld computed it before 0006, from the states and next states blobs.
    fn hash_before_0006(d: &Trajectory) -> String {
        let actions: Vec<f64> = d.actions().iter().flatten().copied().collect();
        let rewards = (!d.rewards.is_empty()).then(|| f64s_to_blob(&d.rewards));
        let labels = d.labels.as_ref().map(|l| l.iter().map(|&b| u8::from(b)).collect());
        let (states, next, actions) =
            (f64s_to_blob(d.states()), f64s_to_blob(d.next_states()), f64s_to_blob(&actions));
        let mut h = Sha256::new();
        h.update((d.len() as u64).to_le_bytes());
        h.update((d.state_dim() as u64).to_le_bytes());
        for part in [Some(&states), Some(&next), Some(&actions), rewards.as_ref(), labels.as_ref()]
        {
            match part {
                Some(bytes) => {
                    h.update([1u8]);
                    h.update((bytes.len() as u64).to_le_bytes());
                    h.update(bytes);
                }
                None => h.update([0u8]),
            }
        }
        hex::encode(h.finalize())
    }

    #[test]
    fn observations_are_stored_once_and_hash_as_before() {
        let (n, t) = (3, 4);
        let obs: Vec<f64> = (0..(t + 1) * n).map(|i| i as f64 * 0.25 - 1.0).collect();
        let actions = (0..t).map(|i| [i as f64; 7]).collect();
        let d = Trajectory::new("demo_1".into(), obs.clone(), n, actions)
            .unwrap()
            .with_rewards(vec![0.5; t])
            .with_labels(Some(vec![true, false, true, true]));
        let e = encode(&d).unwrap();
        assert_eq!(e.observations, f64s_to_blob(&obs), "T + 1 rows, once");
        for variant in [
            d.clone(),
            d.clone().with_rewards(vec![]).with_labels(None),
            d.clone().with_labels(Some(vec![false; t])),
        ] {
            assert_eq!(encode(&variant).unwrap().sha256, hash_before_0006(&variant));
        }
        let jumps = Trajectory::new("j".into(), obs, n, vec![[0.0; 7]; t])
            .unwrap()
            .with_stored_next_states(vec![0.0; t * n])
            .unwrap();
        assert!(encode(&jumps).is_err(), "next states that are not the states shifted by one");
    }
}
