//! Parity with recorded robosuite data: does our environment see what robosuite saw
//! (observations from recorded MuJoCo states), and does our controller move the arm as
//! robosuite's did (recorded actions replayed open loop from the first recorded state)?
//! Run by `ciqld env parity` and by the tests on the human Lift demonstrations.
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use serde::Serialize;

use crate::demos::{Trajectory, robosuite_hdf5};
use crate::error::{Error, Result};
use crate::sim::env::{Env, EnvConfig};
use crate::sim::lift::{LiftTask, OBSERVATION_SIZE};
use crate::sim::scene;

/// Replay horizons, in actions, at which the end-effector error is reported.
pub const REPLAY_HORIZONS: [usize; 3] = [5, 20, 50];
/// Observation slices that are joint values (read straight from qpos/qvel).
const JOINT_SLICES: [std::ops::Range<usize>; 2] = [10..31, 38..50];
/// Observation slices that are poses (kinematics).
const POSE_SLICES: [std::ops::Range<usize>; 2] = [0..10, 31..38];

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct ErrorStats {
    pub median: f64,
    pub max: f64,
}

/// The `ciqld env parity --json` object.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ParityReport {
    pub demos: usize,
    /// Largest absolute error over the joint slices of every recorded observation.
    pub obs_max_err_joint: f64,
    /// Largest absolute error over the position and orientation slices.
    pub obs_max_err_pose: f64,
    /// End-effector position error of the open-loop replay after 5, 20 and 50 actions, mm,
    /// over the demos at least that long.
    pub replay_eef_err_mm: BTreeMap<String, ErrorStats>,
    /// Fraction of replays in which the cube is lifted (robosuite's success).
    pub replay_lift_fraction: f64,
}

/// What one demo contributes.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoParity {
    pub name: String,
    pub obs_max_err_joint: f64,
    pub obs_max_err_pose: f64,
    /// (horizon, error in mm) for the horizons the demo reaches.
    pub replay_eef_err_mm: Vec<(usize, f64)>,
    pub replay_lifted: bool,
}

/// Checks one demo given in both files (`obs`: 50-number observations, `sim`: MuJoCo states).
pub fn check_demo(obs: &Trajectory, sim: &Trajectory, assets: &Path) -> Result<DemoParity> {
    if obs.state_dim() != OBSERVATION_SIZE {
        return Err(Error::invalid(
            "obs",
            format!(
                "{}: states have {} numbers, expected {OBSERVATION_SIZE}",
                obs.name,
                obs.state_dim()
            ),
        ));
    }
    if obs.len() != sim.len() || obs.is_empty() {
        return Err(Error::invalid(
            "sim",
            format!("{}: {} observations but {} MuJoCo states", obs.name, obs.len(), sim.len()),
        ));
    }
    let xml = sim
        .model_file
        .as_deref()
        .or(obs.model_file.as_deref())
        .ok_or_else(|| Error::invalid("sim", format!("{} carries no model_file", sim.name)))?;
    let model = Arc::new(scene::load_recorded(xml, assets)?);
    let task = LiftTask::new(&model)?;
    let mut env = Env::new(model, Box::new(task), EnvConfig::default())?;

    let mut obs_max_err_joint = 0.0f64;
    let mut obs_max_err_pose = 0.0f64;
    for t in 0..=sim.len() {
        let ours = env.observe_recorded_state(sim.state_after(t))?;
        let recorded = obs.state_after(t);
        let err = |slices: &[std::ops::Range<usize>]| {
            slices
                .iter()
                .flat_map(|r| r.clone())
                .map(|i| (ours[i] - recorded[i]).abs())
                .fold(0.0, f64::max)
        };
        obs_max_err_joint = obs_max_err_joint.max(err(&JOINT_SLICES));
        obs_max_err_pose = obs_max_err_pose.max(err(&POSE_SLICES));
    }

    env.set_state(sim.state(0))?;
    let mut replay_eef_err_mm = Vec::new();
    let mut replay_lifted = false;
    for (k, action) in sim.actions().iter().enumerate() {
        let step = env.step(action);
        replay_lifted |= step.success;
        let taken = k + 1;
        if REPLAY_HORIZONS.contains(&taken) {
            let recorded = obs.state_after(taken);
            let err = (0..3)
                .map(|i| (step.observation[31 + i] - recorded[31 + i]).powi(2))
                .sum::<f64>()
                .sqrt();
            replay_eef_err_mm.push((taken, err * 1e3));
        }
    }
    Ok(DemoParity {
        name: obs.name.clone(),
        obs_max_err_joint,
        obs_max_err_pose,
        replay_eef_err_mm,
        replay_lifted,
    })
}

/// Checks every demo of a pair of robosuite files, on all cores.
pub fn check_files(
    obs_path: &Path,
    sim_path: &Path,
    assets: &Path,
) -> Result<(ParityReport, Vec<DemoParity>)> {
    let obs = robosuite_hdf5::read(obs_path)?;
    let sim = robosuite_hdf5::read(sim_path)?;
    if obs.demos.len() != sim.demos.len()
        || obs.demos.iter().zip(&sim.demos).any(|(o, s)| o.name != s.name)
    {
        return Err(Error::invalid(
            "sim",
            "the two files do not hold the same demos in the same order",
        ));
    }
    let pairs: Vec<_> = obs.demos.iter().zip(&sim.demos).collect();
    let threads =
        std::thread::available_parallelism().map_or(1, |n| n.get()).min(pairs.len().max(1));
    let chunk = pairs.len().div_ceil(threads).max(1);
    let results: Vec<Result<DemoParity>> = std::thread::scope(|s| {
        let handles: Vec<_> = pairs
            .chunks(chunk)
            .map(|part| {
                s.spawn(move || {
                    part.iter().map(|(o, si)| check_demo(o, si, assets)).collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("parity worker panicked")).collect()
    });
    let demos = results.into_iter().collect::<Result<Vec<_>>>()?;
    Ok((summarise(&demos), demos))
}

/// Aggregates per-demo results into the report.
pub fn summarise(demos: &[DemoParity]) -> ParityReport {
    let mut replay_eef_err_mm = BTreeMap::new();
    for horizon in REPLAY_HORIZONS {
        let mut errs: Vec<f64> = demos
            .iter()
            .flat_map(|d| {
                d.replay_eef_err_mm.iter().filter(|(h, _)| *h == horizon).map(|(_, e)| *e)
            })
            .collect();
        if errs.is_empty() {
            continue;
        }
        errs.sort_by(f64::total_cmp);
        replay_eef_err_mm.insert(
            horizon.to_string(),
            ErrorStats { median: median(&errs), max: errs[errs.len() - 1] },
        );
    }
    ParityReport {
        demos: demos.len(),
        obs_max_err_joint: demos.iter().map(|d| d.obs_max_err_joint).fold(0.0, f64::max),
        obs_max_err_pose: demos.iter().map(|d| d.obs_max_err_pose).fold(0.0, f64::max),
        replay_eef_err_mm,
        replay_lift_fraction: if demos.is_empty() {
            0.0
        } else {
            demos.iter().filter(|d| d.replay_lifted).count() as f64 / demos.len() as f64
        },
    }
}

/// Median of sorted values.
fn median(sorted: &[f64]) -> f64 {
    let n = sorted.len();
    if n % 2 == 1 { sorted[n / 2] } else { 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summary_takes_medians_and_maxima_per_horizon() {
        let demo = |e5: f64, e20: Option<f64>, lifted| DemoParity {
            name: String::new(),
            obs_max_err_joint: e5 * 1e-12,
            obs_max_err_pose: e5 * 1e-9,
            replay_eef_err_mm: std::iter::once((5, e5)).chain(e20.map(|e| (20, e))).collect(),
            replay_lifted: lifted,
        };
        let r = summarise(&[
            demo(1.0, Some(4.0), true),
            demo(3.0, None, false),
            demo(2.0, Some(6.0), true),
        ]);
        assert_eq!(r.demos, 3);
        assert_eq!(r.replay_eef_err_mm["5"], ErrorStats { median: 2.0, max: 3.0 });
        assert_eq!(r.replay_eef_err_mm["20"], ErrorStats { median: 5.0, max: 6.0 });
        assert!(!r.replay_eef_err_mm.contains_key("50"));
        assert!((r.replay_lift_fraction - 2.0 / 3.0).abs() < 1e-15);
        assert_eq!(r.obs_max_err_pose, 3.0 * 1e-9);
    }
}
