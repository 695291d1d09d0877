//! How a run chooses the checkpoint it serves, as the authors' runs did (docs/method.md,
//! section 10): screening scores rank checkpoints during
//! training, the best few are kept on disk, and at the end each kept one and the last are
//! re-tested on held-out episodes. A screening score is the maximum of many noisy 10-episode
//! draws, so it overstates its checkpoint; the re-test, on other episodes, does not.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::checkpoint;
use super::config::TrainConfig;
use super::evaluate::{Evaluation, evaluate_until};
use super::train::TrainOutcome;
use crate::error::Result;
use crate::sim::registry::CompiledEnv;
use tch::Device;

/// First episode seed of the screening evaluations (the same episodes every time), far from
/// the training episodes' seeds (`seed * 1 000 003 + k`) and from the test's.
pub const SCREEN_SEED_BASE: u64 = 1 << 40;

/// First episode seed of test seed `s`: its episodes are `base + k`, k < test_episodes.
pub fn test_seed_base(s: usize) -> u64 {
    (1 << 41) + ((s as u64) << 20)
}

/// A checkpoint's re-test: pooled over the test seeds, and per seed (the spread the paper
/// reports is over these).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Test {
    pub step: usize,
    /// The last checkpoint (else a kept screened one).
    pub last: bool,
    pub evaluation: Evaluation,
    pub seeds: Vec<Evaluation>,
}

/// The order of screened checkpoints: the lift criterion (the authors' score), then grasp,
/// then the later one.
fn screen_key(step: usize, e: &Evaluation) -> (usize, usize, usize) {
    (e.lifts(), e.grasps(), step)
}

/// Adds a screening to the kept list (best first, at most `keep_top`); whether it stays.
pub fn keep(
    kept: &mut Vec<(usize, Evaluation)>,
    step: usize,
    evaluation: Evaluation,
    keep_top: usize,
) -> bool {
    kept.retain(|(s, _)| *s != step);
    kept.push((step, evaluation));
    kept.sort_by_key(|(s, e)| std::cmp::Reverse(screen_key(*s, e)));
    kept.truncate(keep_top);
    kept.iter().any(|(s, _)| *s == step)
}

/// The update of the run's best screening so far: the first to reach the most lifts, then
/// grasps (a later screening that only equals it does not count as better).
pub fn best_screening(screenings: &[(usize, Evaluation)]) -> Option<usize> {
    let mut best: Option<(usize, (usize, usize))> = None;
    for (step, e) in screenings {
        let score = (e.lifts(), e.grasps());
        if best.is_none_or(|(_, b)| score > b) {
            best = Some((*step, score));
        }
    }
    best.map(|(step, _)| step)
}

/// Where a run with `patience` (0: none) stops at update `step`: the update of its best
/// screening, when `patience` updates or more have passed since it without a better one.
pub fn patience_spent(
    screenings: &[(usize, Evaluation)],
    step: usize,
    patience: usize,
) -> Option<usize> {
    let best = best_screening(screenings).filter(|_| patience > 0)?;
    (step.saturating_sub(best) >= patience).then_some(best)
}

/// The folder of the screened checkpoint at `step`.
pub fn screened_dir(out: &Path, step: usize) -> PathBuf {
    out.join("screened").join(step.to_string())
}

/// Removes the screened checkpoints not in `kept`. Run when the run is saved (and when a
/// saved run resumes), not when a checkpoint drops out of the list: a run resumed from its
/// last save must find every checkpoint that save kept.
pub fn prune_screened(out: &Path, kept: &[(usize, Evaluation)]) {
    let Ok(entries) = std::fs::read_dir(out.join("screened")) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let step = name.to_str().and_then(|n| n.parse::<usize>().ok());
        if step.is_none_or(|s| !kept.iter().any(|(k, _)| *k == s)) {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// The re-tested checkpoint to serve: the highest grasp rate (the paper's criterion), then
/// lift, then the earlier (less training for the same result).
pub fn best_test(tests: &[Test]) -> Option<&Test> {
    tests.iter().max_by(|a, b| {
        (a.evaluation.grasps(), a.evaluation.lifts(), std::cmp::Reverse(a.step)).cmp(&(
            b.evaluation.grasps(),
            b.evaluation.lifts(),
            std::cmp::Reverse(b.step),
        ))
    })
}

/// Re-tests each kept checkpoint (oldest first) and the last, skipping those `outcome`
/// already holds; `report` is given each test once `outcome` holds it. False when `stop` or
/// `report` asked to stop.
pub(crate) fn run_tests(
    compiled: &CompiledEnv,
    config: &TrainConfig,
    out: &Path,
    outcome: &mut TrainOutcome,
    threads: usize,
    stop: &dyn Fn() -> bool,
    report: &mut dyn FnMut(&Test, &TrainOutcome) -> Result<bool>,
) -> Result<bool> {
    if config.test_episodes == 0 {
        return Ok(true);
    }
    let mut todo: Vec<(usize, bool)> = outcome
        .kept
        .iter()
        .filter(|(s, _)| *s != outcome.updates)
        .map(|(s, _)| (*s, false))
        .collect();
    todo.sort_unstable();
    todo.push((outcome.updates, true));
    // One observation row per episode: no libtorch team (see the screening).
    tch::set_num_threads(1);
    for (step, last) in todo {
        if outcome.tests.iter().any(|t| t.step == step && t.last == last) {
            continue;
        }
        let dir = if last { out.join("last") } else { screened_dir(out, step) };
        let (learner, _) = checkpoint::load(&dir, Device::Cpu)?;
        let policy = learner.policy();
        let mut seeds = Vec::with_capacity(config.test_seeds);
        for s in 0..config.test_seeds {
            match evaluate_until(
                &policy,
                compiled,
                config.test_episodes,
                config.test_horizon,
                test_seed_base(s),
                threads,
                stop,
            ) {
                Ok(e) => seeds.push(e),
                Err(crate::error::Error::Cancelled) => return Ok(false),
                Err(e) => return Err(e),
            }
        }
        let test = Test { step, last, evaluation: Evaluation::pooled(&seeds), seeds };
        outcome.tests.push(test.clone());
        if !report(&test, outcome)? {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Writes `out/best`: the best re-tested checkpoint, or without a re-test the best screened
/// one (else the last); returns its update.
pub(crate) fn choose_best(out: &Path, outcome: &mut TrainOutcome) -> Result<usize> {
    let (step, last, rate, tested) = match best_test(&outcome.tests) {
        Some(t) => (t.step, t.last, Some(t.evaluation.grasp_success_rate), Some(t.evaluation)),
        None => match outcome.kept.first() {
            Some((step, e)) => (*step, *step == outcome.updates, Some(e.grasp_success_rate), None),
            None => (outcome.updates, true, None, None),
        },
    };
    let source = if last { out.join("last") } else { screened_dir(out, step) };
    let best = checkpoint::copy_as(&source, &out.join("best"), |m| {
        m.success_rate = rate;
        m.tested = tested;
    })?;
    outcome.checkpoints.insert(0, ("best", best));
    // The last checkpoint's manifest carries its own re-test.
    if let Some(t) = outcome.tests.iter().find(|t| t.last) {
        let e = t.evaluation;
        let last = checkpoint::annotate(&out.join("last"), |m| {
            m.success_rate = Some(e.grasp_success_rate);
            m.tested = Some(e);
        })?;
        outcome.checkpoints.retain(|(kind, _)| *kind != "last");
        outcome.checkpoints.push(("last", last));
    }
    outcome.best_step = Some(step);
    outcome.best_grasp_success_rate = rate;
    Ok(step)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn e(episodes: usize, grasps: usize, lifts: usize) -> Evaluation {
        Evaluation {
            episodes,
            grasp_success_rate: grasps as f64 / episodes as f64,
            lift_success_rate: lifts as f64 / episodes as f64,
            ..Evaluation::default()
        }
    }

    #[test]
    fn the_kept_list_holds_the_top_screenings_by_lift_then_grasp_then_the_later() {
        let mut kept = Vec::new();
        assert!(keep(&mut kept, 1000, e(10, 2, 1), 2));
        assert!(keep(&mut kept, 2000, e(10, 5, 3), 2));
        // Lower than both: not kept.
        assert!(!keep(&mut kept, 3000, e(10, 9, 0), 2));
        // Ties 1000's lift; more grasps wins, 1000 drops out.
        assert!(keep(&mut kept, 4000, e(10, 4, 1), 2));
        assert_eq!(kept.iter().map(|k| k.0).collect::<Vec<_>>(), [2000, 4000]);
        // An exact tie goes to the later checkpoint.
        assert!(keep(&mut kept, 5000, e(10, 4, 1), 2));
        assert_eq!(kept.iter().map(|k| k.0).collect::<Vec<_>>(), [2000, 5000]);
        assert!(!keep(&mut kept, 6000, e(10, 0, 0), 0));
    }

    #[test]
    fn patience_counts_from_the_first_screening_that_no_later_one_beats() {
        let s = [
            (1000, e(10, 0, 0)),
            (2000, e(10, 3, 1)),
            (3000, e(10, 9, 0)),
            (4000, e(10, 1, 1)),
            (5000, e(10, 2, 1)),
        ];
        // More lifts beat more grasps (3000's 9 grasps, no lift); 4000 and 5000 tie 2000's
        // lift with fewer grasps: 2000 stays the best.
        assert_eq!(best_screening(&s), Some(2000));
        assert_eq!(best_screening(&s[..1]), Some(1000));
        assert_eq!(best_screening(&[]), None);
        assert_eq!(patience_spent(&s, 5000, 3000), Some(2000));
        assert_eq!(patience_spent(&s, 5000, 3001), None);
        assert_eq!(patience_spent(&s, 5000, 0), None, "0: no patience");
        assert_eq!(patience_spent(&[], 5000, 1), None, "nothing screened yet");
        // An equal score later does not reset it: a run that never lifts stops too.
        let flat = [(1000, e(10, 0, 0)), (2000, e(10, 0, 0)), (3000, e(10, 0, 0))];
        assert_eq!(patience_spent(&flat, 3000, 2000), Some(1000));
    }

    #[test]
    fn the_best_test_has_the_most_grasps_then_lifts_then_the_fewest_updates() {
        let t = |step, grasps, lifts| Test {
            step,
            last: false,
            evaluation: e(200, grasps, lifts),
            seeds: Vec::new(),
        };
        let tests = [t(1000, 120, 90), t(2000, 130, 80), t(3000, 130, 85), t(4000, 130, 85)];
        assert_eq!(best_test(&tests).unwrap().step, 3000);
        assert!(best_test(&[]).is_none());
    }

    #[test]
    fn pruning_keeps_exactly_the_kept_folders() {
        let dir = tempfile::tempdir().unwrap();
        for step in [1000, 2000, 3000] {
            std::fs::create_dir_all(screened_dir(dir.path(), step)).unwrap();
        }
        std::fs::create_dir_all(dir.path().join("screened").join("stray")).unwrap();
        prune_screened(dir.path(), &[(2000, e(10, 1, 1))]);
        let mut left: Vec<String> = std::fs::read_dir(dir.path().join("screened"))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(left, ["2000"]);
        // Seeds of the screening and the test streams never meet.
        assert!(
            SCREEN_SEED_BASE + 1000 < test_seed_base(0)
                && test_seed_base(0) + 10_000 < test_seed_base(1)
        );
    }
}
