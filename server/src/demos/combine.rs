//! Combinations of datasets (the paper's Better-Worse mixes): which trajectories of each
//! part a combination takes.
use rand::SeedableRng;

use crate::error::{Error, Result};

/// One dataset a combination draws from: its id and its trajectories' lengths.
#[derive(Debug, Clone, Copy)]
pub struct Part<'a> {
    pub dataset_id: i64,
    pub lengths: &'a [usize],
}

/// What a combination takes: (dataset id, positions) per part, in order.
pub type Picks = Vec<(i64, Vec<usize>)>;

/// The positions taken from each part, in order, and the transitions they hold. `total` 0
/// takes every trajectory of every part; otherwise `total` trajectories split as evenly as
/// possible (the first parts take one more where it does not divide), the first of each
/// part or, with `seed`, a seeded sample of each (kept in the part's order). A part with
/// fewer trajectories than its share is FAILED_PRECONDITION.
pub fn picks(parts: &[Part<'_>], total: u32, seed: Option<u64>) -> Result<(Picks, usize)> {
    let k = parts.len().max(1);
    let mut rng = seed.map(rand_chacha::ChaCha8Rng::seed_from_u64);
    let mut picks = Vec::with_capacity(parts.len());
    let mut transitions = 0usize;
    for (i, part) in parts.iter().enumerate() {
        let have = part.lengths.len();
        let want = if total == 0 {
            have
        } else {
            total as usize / k + usize::from(i < total as usize % k)
        };
        if want > have {
            return Err(Error::FailedPrecondition(format!(
                "dataset {} has {have} trajectories; the combination needs {want} of it",
                part.dataset_id
            )));
        }
        let positions: Vec<usize> = match rng.as_mut() {
            Some(rng) => {
                let mut p = rand::seq::index::sample(rng, have, want).into_vec();
                p.sort_unstable();
                p
            }
            None => (0..want).collect(),
        };
        transitions += positions.iter().map(|&p| part.lengths[p]).sum::<usize>();
        picks.push((part.dataset_id, positions));
    }
    Ok((picks, transitions))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_total_splits_evenly_and_a_seed_samples_in_order() {
        let (a, b) = ([10, 20, 30, 40], [5, 6, 7]);
        let parts = [Part { dataset_id: 1, lengths: &a }, Part { dataset_id: 2, lengths: &b }];
        let (all, transitions) = picks(&parts, 0, None).unwrap();
        assert_eq!(all, vec![(1, vec![0, 1, 2, 3]), (2, vec![0, 1, 2])]);
        assert_eq!(transitions, 118);
        let (first, transitions) = picks(&parts, 5, None).unwrap();
        assert_eq!(first, vec![(1, vec![0, 1, 2]), (2, vec![0, 1])]);
        assert_eq!(transitions, 60 + 11);
        let (sampled, _) = picks(&parts, 5, Some(3)).unwrap();
        assert_eq!(sampled, picks(&parts, 5, Some(3)).unwrap().0, "the seed decides");
        for (_, p) in &sampled {
            assert!(p.windows(2).all(|w| w[0] < w[1]), "in the part's order, each once: {p:?}");
        }
        assert_eq!(sampled.iter().map(|(_, p)| p.len()).collect::<Vec<_>>(), [3, 2]);
        assert!(
            matches!(picks(&parts, 8, None), Err(Error::FailedPrecondition(m)) if m.contains("dataset 2 has 3"))
        );
    }
}
