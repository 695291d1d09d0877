//! Scoring a stored dataset's confidence: its trajectories read from the store a page at a
//! time (never the whole dataset at once), scored off the async executor, the run recorded,
//! and each trajectory's weights handed out afterwards, again a page at a time.
use std::ops::Range;

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::error::{Error, Result};
use crate::learn::confidence::{self, ConfidenceParams, ConfidenceSummary};
use crate::sim::registry;
use crate::store::Store;

/// Transitions read from the store at a time (at least one trajectory).
pub const PAGE_TRANSITIONS: usize = 20_000;

/// A scored dataset: the recorded run and every trajectory's weights, in order.
#[derive(Debug)]
pub struct Scored {
    pub run_id: i64,
    pub summary: ConfidenceSummary,
    dataset_id: i64,
    pages: Vec<(usize, usize)>,
    weights: Vec<Vec<f64>>,
    /// The observation columns of the end effector's position.
    eef: Range<usize>,
}

/// One trajectory's weights, with its end-effector path (for plots).
#[derive(Debug, Clone, PartialEq)]
pub struct ScoredTrajectory {
    pub index: usize,
    pub name: String,
    pub weights: Vec<f64>,
    /// T x 3, row-major.
    pub eef_positions: Vec<f64>,
}

/// Scores dataset `dataset_id` with `params` and records the run. Stops with CANCELLED
/// between pages once `cancel` is cancelled.
pub async fn score(
    store: &Store,
    dataset_id: i64,
    params: ConfidenceParams,
    cancel: &CancellationToken,
) -> Result<Scored> {
    let info = store.dataset(dataset_id).await?;
    let spec = registry::spec(&info.env)?;
    let pages = pages(&info.lengths);
    let (mut weights, mut labels) = (Vec::with_capacity(info.lengths.len()), Some(Vec::new()));
    for &(first, count) in &pages {
        let page = store.dataset_demos_page(dataset_id, first, count).await?;
        if cancel.is_cancelled() {
            return Err(Error::Cancelled);
        }
        let spec = spec.clone();
        let (page_weights, page_labels) = tokio::task::spawn_blocking(move || -> Result<_> {
            let labels: Option<Vec<bool>> = page
                .iter()
                .map(|d| d.labels.clone())
                .collect::<Option<Vec<_>>>()
                .map(|l| l.concat());
            Ok((confidence::score_demos(&page, &spec, &params)?, labels))
        })
        .await
        .map_err(|e| Error::Internal(e.into()))??;
        weights.extend(page_weights);
        labels = labels.zip(page_labels).map(|(mut all, page)| {
            all.extend(page);
            all
        });
    }
    let flat: Vec<f64> = weights.iter().flatten().copied().collect();
    let summary = confidence::summarise(&flat, labels.as_deref());
    drop((flat, labels));
    let eef = spec.slice(&spec.confidence_eef).expect("scoring checked the slice");
    let run_id = store
        .insert_confidence_run(
            dataset_id,
            &serde_json::to_value(params).expect("params serialise"),
            &serde_json::to_value(&summary).expect("summaries serialise"),
        )
        .await?;
    Ok(Scored { run_id, summary, dataset_id, pages, weights, eef })
}

impl Scored {
    /// Each trajectory's weights, in order, read back a page at a time; the receiver ends
    /// after the last or when dropped.
    pub fn trajectories(self, store: Store) -> mpsc::Receiver<Result<ScoredTrajectory>> {
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            let mut weights = self.weights.into_iter();
            let mut index = 0;
            for (first, count) in self.pages {
                let page = match store.dataset_demos_page(self.dataset_id, first, count).await {
                    Ok(page) => page,
                    Err(e) => return drop(tx.send(Err(e)).await),
                };
                for d in page {
                    let eef_positions = d
                        .states()
                        .chunks_exact(d.state_dim())
                        .flat_map(|row| row[self.eef.clone()].to_vec())
                        .collect();
                    let item = ScoredTrajectory {
                        index,
                        name: d.name,
                        weights: weights.next().unwrap_or_default(),
                        eef_positions,
                    };
                    index += 1;
                    if tx.send(Ok(item)).await.is_err() {
                        return;
                    }
                }
            }
            crate::learn::memory::return_freed();
        });
        rx
    }
}

/// (first position, trajectories) of each page of a dataset with these lengths.
pub fn pages(lengths: &[usize]) -> Vec<(usize, usize)> {
    let mut pages = Vec::new();
    let (mut first, mut held) = (0, 0);
    for (i, &length) in lengths.iter().enumerate() {
        if held > 0 && held + length > PAGE_TRANSITIONS {
            pages.push((first, i - first));
            (first, held) = (i, 0);
        }
        held += length;
    }
    if first < lengths.len() {
        pages.push((first, lengths.len() - first));
    }
    pages
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pages_cover_every_trajectory_once_in_order_within_the_page_size() {
        let lengths = vec![15_000, 4_000, 3_000, 30_000, 1, 19_999, 2];
        let pages = pages(&lengths);
        assert_eq!(pages, vec![(0, 2), (2, 1), (3, 1), (4, 2), (6, 1)]);
        let mut next = 0;
        for &(first, count) in &pages {
            assert_eq!(first, next);
            let held: usize = lengths[first..first + count].iter().sum();
            assert!(count == 1 || held <= PAGE_TRANSITIONS, "{first}: {held}");
            next = first + count;
        }
        assert_eq!(next, lengths.len());
        assert!(super::pages(&[]).is_empty());
    }
}
