//! A scripted, deliberately imperfect demonstrator for the Lift task, since most users have
//! no haptic rig at hand and the tests need data. It drives the environment closed loop the
//! way a teleoperator does (end-effector steps toward a target, gripper open or closed) and
//! labels every transition with the intent behind it: purposeful (moving the task forward)
//! or noise (a detour, a hesitation, jitter, an overshoot, aimless motion).
//!
//! - Better: 100-150 actions, a near-straight approach, grasp, lift, then the dozen
//!   success-holding steps robosuite's collection tools record.
//! - Worse: 200-400 actions: the same plan interrupted by detours, hesitations, overshoots
//!   and jitter.
//! - Failed: 500 actions that never lift the cube: misaimed approaches, grasps at air,
//!   wandering.
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::Trajectory;
use crate::error::{Error, Result};
use crate::sim::env::{Env, EnvConfig};
use crate::sim::registry::CompiledEnv;

/// Which kind of demonstrator to imitate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Quality {
    Better,
    Worse,
    Failed,
}

impl Quality {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "better" => Ok(Self::Better),
            "worse" => Ok(Self::Worse),
            "failed" => Ok(Self::Failed),
            other => Err(Error::invalid(
                "quality",
                format!("{} is not one of better, worse, failed", crate::error::quote(other)),
            )),
        }
    }

    /// The range of lengths (actions) a trajectory of this kind has.
    pub fn lengths(self) -> std::ops::RangeInclusive<usize> {
        match self {
            Self::Better => 100..=150,
            Self::Worse => 200..=400,
            Self::Failed => 500..=500,
        }
    }
}

/// One generated trajectory, in both of robosuite's state layouts.
#[derive(Debug, Clone)]
pub struct ScriptedDemo {
    /// Observations (T x 50) and MuJoCo states (T x 40), as `.obs.hdf5` and `.sim.hdf5` hold them.
    pub obs: Trajectory,
    pub sim: Trajectory,
    pub success: bool,
}

/// Actions after success that robosuite's collection keeps recording.
const HOLD_AFTER_SUCCESS: usize = 12;
/// Height above the cube of the pre-grasp waypoint, metres.
const PREGRASP_HEIGHT: f64 = 0.08;
/// How far the cube is lifted before holding, metres.
const LIFT_TARGET: f64 = 0.10;
/// Actions the gripper is kept closed before lifting (it closes fully in 8).
const CLOSE_ACTIONS: usize = 10;

/// Height above the cube centre at which the gripper closes, metres (the human Better demos
/// close 1 to 4 cm above it; lower, the finger tips meet the table).
const GRASP_HEIGHT: f64 = 0.015;

/// Observation indices used by the script (iiwa-lift-v1).
const CUBE: std::ops::Range<usize> = 0..3;
const CUBE_QUAT: std::ops::Range<usize> = 3..7;
const EEF: std::ops::Range<usize> = 31..34;
const EEF_QUAT: std::ops::Range<usize> = 34..38;

/// Heading (rotation about world z) of an x y z w quaternion's x axis, radians.
fn heading(q: &[f64]) -> f64 {
    let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
    (2.0 * (x * y + w * z)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// The yaw action that turns the gripper toward the nearest face alignment with the cube
/// (a cube looks the same every quarter turn).
fn align_yaw(obs: &[f64]) -> f64 {
    let quarter = std::f64::consts::FRAC_PI_2;
    let error = heading(&obs[CUBE_QUAT]) - heading(&obs[EEF_QUAT]);
    let error = error - quarter * (error / quarter).round();
    (error / 0.5).clamp(-0.3, 0.3)
}

fn vec3(v: &[f64]) -> [f64; 3] {
    [v[0], v[1], v[2]]
}

/// A proportional step toward `target`, as a teleoperator's hand gives it: one action unit
/// moves 5 cm, capped at `speed`.
fn toward(eef: [f64; 3], target: [f64; 3], speed: f64) -> [f64; 3] {
    std::array::from_fn(|i| ((target[i] - eef[i]) / 0.05 * 1.5).clamp(-speed, speed))
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// What the script does next.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Descend,
    Close(usize),
    Lift,
    Hold(usize),
}

/// A noise episode inserted into a Worse or Failed trajectory.
#[derive(Debug, Clone, Copy)]
enum Noise {
    /// Move to a point away from the task for a while.
    Detour { target: [f64; 3], steps: usize },
    /// Stop, with small tremor.
    Hesitate { steps: usize },
    /// Go past the current target by this offset, then come back.
    Overshoot { offset: [f64; 3], steps: usize },
}

struct Recorder {
    obs: Vec<Vec<f64>>,
    sim: Vec<Vec<f64>>,
    actions: Vec<crate::sim::Action>,
    rewards: Vec<f64>,
    labels: Vec<bool>,
    success: bool,
}

impl Recorder {
    fn new(env: &Env, first: Vec<f64>) -> Self {
        Self {
            obs: vec![first],
            sim: vec![env.state()],
            actions: Vec::new(),
            rewards: Vec::new(),
            labels: Vec::new(),
            success: false,
        }
    }

    fn step(
        &mut self,
        env: &mut Env,
        xyz: [f64; 3],
        yaw: f64,
        grip: f64,
        purposeful: bool,
    ) -> bool {
        let action = [xyz[0], xyz[1], xyz[2], 0.0, 0.0, yaw, grip];
        let step = env.step(&action);
        self.success |= step.success;
        self.actions.push(action);
        self.rewards.push(step.reward.total());
        self.labels.push(purposeful);
        self.obs.push(step.observation);
        self.sim.push(env.state());
        step.success
    }

    fn last_obs(&self) -> &[f64] {
        self.obs.last().expect("at least the first observation")
    }

    fn len(&self) -> usize {
        self.actions.len()
    }

    fn finish(self, name: String, model_file: &str) -> ScriptedDemo {
        let demo = |states: &[Vec<f64>]| {
            let dim = states[0].len();
            let observations = states.iter().flatten().copied().collect();
            Trajectory::new(name.clone(), observations, dim, self.actions.clone())
                .expect("one state more than actions")
                .with_rewards(self.rewards.clone())
                .with_model_file(Some(model_file.to_owned()))
                .with_labels(Some(self.labels.clone()))
        };
        ScriptedDemo { obs: demo(&self.obs), sim: demo(&self.sim), success: self.success }
    }
}

/// Runs the nominal plan (approach, descend, close, lift, hold) for at most `budget`
/// actions, inserting noise episodes from `noise` whenever `noise_due` says so.
fn run_plan(
    env: &mut Env,
    rec: &mut Recorder,
    rng: &mut ChaCha8Rng,
    speed: f64,
    budget: usize,
    mut noise_due: impl FnMut(&mut ChaCha8Rng, Phase, usize) -> Option<Noise>,
    jitter: f64,
) {
    let tremor = Normal::new(0.0, jitter.max(1e-12)).expect("finite");
    let mut phase = Phase::Approach;
    let mut grip = -1.0;
    let mut grasp_cube = [0.0; 3];
    while rec.len() < budget {
        let obs = rec.last_obs().to_vec();
        let (eef, cube) = (vec3(&obs[EEF]), vec3(&obs[CUBE]));
        if let Some(noise) = noise_due(rng, phase, rec.len()) {
            run_noise(rec, env, rng, noise, grip, budget);
            continue;
        }
        let target = match phase {
            Phase::Approach => [cube[0], cube[1], cube[2] + PREGRASP_HEIGHT],
            Phase::Descend => [cube[0], cube[1], cube[2] + GRASP_HEIGHT],
            Phase::Close(_) | Phase::Hold(_) => eef,
            Phase::Lift => [grasp_cube[0], grasp_cube[1], grasp_cube[2] + LIFT_TARGET],
        };
        let mut xyz = toward(eef, target, speed);
        if jitter > 0.0 {
            for v in &mut xyz {
                *v = (*v + tremor.sample(rng)).clamp(-1.0, 1.0);
            }
        }
        if matches!(phase, Phase::Close(_)) {
            grip = 1.0;
        }
        let yaw =
            if matches!(phase, Phase::Approach | Phase::Descend) { align_yaw(&obs) } else { 0.0 };
        let succeeded = rec.step(env, xyz, yaw, grip, true);
        phase = match phase {
            Phase::Approach if distance(eef, target) < 0.012 => Phase::Descend,
            Phase::Descend if distance(eef, target) < 0.008 => Phase::Close(0),
            Phase::Close(n) if n + 1 >= CLOSE_ACTIONS => {
                grasp_cube = cube;
                Phase::Lift
            }
            Phase::Close(n) => Phase::Close(n + 1),
            Phase::Lift if succeeded => Phase::Hold(0),
            Phase::Hold(n) if n + 1 >= HOLD_AFTER_SUCCESS => return,
            Phase::Hold(n) => Phase::Hold(n + 1),
            other => other,
        };
    }
}

fn run_noise(
    rec: &mut Recorder,
    env: &mut Env,
    rng: &mut ChaCha8Rng,
    noise: Noise,
    grip: f64,
    budget: usize,
) {
    let tremor = Normal::new(0.0, 0.02).expect("finite");
    let start_eef = vec3(&rec.last_obs()[EEF]);
    let (target, steps, speed) = match noise {
        Noise::Detour { target, steps } => (Some(target), steps, 0.6),
        Noise::Hesitate { steps } => (None, steps, 0.0),
        Noise::Overshoot { offset, steps } => {
            (Some(std::array::from_fn(|i| start_eef[i] + offset[i])), steps, 0.8)
        }
    };
    for _ in 0..steps {
        if rec.len() >= budget {
            return;
        }
        let eef = vec3(&rec.last_obs()[EEF]);
        let xyz = match target {
            Some(t) => toward(eef, t, speed),
            None => std::array::from_fn(|_| tremor.sample(rng)),
        };
        rec.step(env, xyz, 0.0, grip, false);
    }
}

/// A random point of the workspace away from the cube: what a distracted operator visits.
fn detour_target(rng: &mut ChaCha8Rng, cube: [f64; 3]) -> [f64; 3] {
    let angle = rng.random_range(0.0..std::f64::consts::TAU);
    let radius = rng.random_range(0.10..0.22);
    [
        cube[0] + radius * angle.cos(),
        cube[1] + radius * angle.sin(),
        cube[2] + rng.random_range(0.08..0.25),
    ]
}

/// Generates one trajectory of `quality` from episode seed `seed`.
pub fn generate(
    compiled: &CompiledEnv,
    quality: Quality,
    seed: u64,
    name: String,
) -> Result<ScriptedDemo> {
    if compiled.spec.id != "iiwa-lift-v1" {
        return Err(Error::invalid(
            "env",
            format!("the scripted demonstrator drives iiwa-lift-v1, not {}", compiled.spec.id),
        ));
    }
    let mut env = compiled.instance(EnvConfig::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_de30);
    let first = env.reset(seed);
    let mut rec = Recorder::new(&env, first);
    let lengths = quality.lengths();
    match quality {
        Quality::Better => {
            // A steady hand: a speed that puts the whole demo at 100-150 actions.
            let speed = rng.random_range(0.12..0.17);
            run_plan(&mut env, &mut rec, &mut rng, speed, *lengths.end(), |_, _, _| None, 0.0);
        }
        Quality::Worse => {
            let speed = rng.random_range(0.35..0.6);
            let episodes = rng.random_range(4..8);
            let cube = vec3(&rec.last_obs()[CUBE]);
            let mut due: Vec<(usize, Noise)> = (0..episodes)
                .map(|_| {
                    let at = rng.random_range(0..120);
                    let noise = match rng.random_range(0..3) {
                        0 => Noise::Detour {
                            target: detour_target(&mut rng, cube),
                            steps: rng.random_range(20..40),
                        },
                        1 => Noise::Hesitate { steps: rng.random_range(12..30) },
                        _ => Noise::Overshoot {
                            offset: [
                                rng.random_range(-0.08..0.08),
                                rng.random_range(-0.08..0.08),
                                rng.random_range(0.0..0.06),
                            ],
                            steps: rng.random_range(8..16),
                        },
                    };
                    (at, noise)
                })
                .collect();
            due.sort_by_key(|(at, _)| std::cmp::Reverse(*at));
            // Noise only interrupts the reach (approach and descent), as in the human Worse set.
            run_plan(
                &mut env,
                &mut rec,
                &mut rng,
                speed,
                *lengths.end(),
                // Whatever noise is still due happens before the grasp (during the descent).
                |_, phase, t| match due.last() {
                    Some(&(at, noise))
                        if (at <= t && phase == Phase::Approach) || phase == Phase::Descend =>
                    {
                        due.pop();
                        Some(noise)
                    }
                    _ => None,
                },
                0.08,
            );
        }
        Quality::Failed => {
            // Aim at a point beside the cube, grasp air, wander, try again: never lift.
            while rec.len() < *lengths.end() {
                let cube = vec3(&rec.last_obs()[CUBE]);
                let angle = rng.random_range(0.0..std::f64::consts::TAU);
                let miss = rng.random_range(0.05..0.09);
                let wrong = [
                    cube[0] + miss * angle.cos(),
                    cube[1] + miss * angle.sin(),
                    cube[2] + rng.random_range(0.0..0.03),
                ];
                for noise in [
                    Noise::Detour {
                        target: [wrong[0], wrong[1], wrong[2] + PREGRASP_HEIGHT],
                        steps: rng.random_range(20..40),
                    },
                    Noise::Detour { target: wrong, steps: rng.random_range(10..25) },
                ] {
                    run_noise(&mut rec, &mut env, &mut rng, noise, -1.0, *lengths.end());
                }
                for _ in 0..CLOSE_ACTIONS {
                    if rec.len() >= *lengths.end() {
                        break;
                    }
                    rec.step(&mut env, [0.0; 3], 0.0, 1.0, false);
                }
                let wander = Noise::Detour {
                    target: detour_target(&mut rng, cube),
                    steps: rng.random_range(20..50),
                };
                run_noise(&mut rec, &mut env, &mut rng, wander, -1.0, *lengths.end());
                let pause = Noise::Hesitate { steps: rng.random_range(5..20) };
                run_noise(&mut rec, &mut env, &mut rng, pause, -1.0, *lengths.end());
            }
        }
    }
    Ok(rec.finish(name, &compiled.model_xml))
}

/// Generates `count` trajectories of `quality`, episode seeds `seed`, `seed + 1`, ...,
/// named `demo_1`, `demo_2`, ... A trajectory whose length falls outside its kind's range
/// is redrawn with the next seed, and so is a Failed one that lifts the cube by accident;
/// success never decides what is kept otherwise.
///
/// Returns the trajectories and how many episodes were drawn in all.
pub fn generate_set(
    compiled: &CompiledEnv,
    quality: Quality,
    count: usize,
    seed: u64,
) -> Result<(Vec<ScriptedDemo>, usize)> {
    generate_set_until(compiled, quality, count, seed, &|| false)
}

/// [`generate_set`], asking `stop` before each episode (CANCELLED when it says so).
pub fn generate_set_until(
    compiled: &CompiledEnv,
    quality: Quality,
    count: usize,
    seed: u64,
    stop: &dyn Fn() -> bool,
) -> Result<(Vec<ScriptedDemo>, usize)> {
    let mut demos = Vec::with_capacity(count);
    let mut next = seed;
    // Bounded: a demonstrator that cannot produce its kind is a bug to report, not a hang.
    let limit = (count as u64).checked_mul(20).and_then(|d| d.checked_add(100)).and_then(|d| seed.checked_add(d)).ok_or_else(|| {
        Error::invalid("seed", format!("{seed}: the episodes after it (up to 20 per trajectory) would pass the largest seed; see bounds::datasets::GENERATE_SEED"))
    })?;
    while demos.len() < count {
        if stop() {
            return Err(Error::Cancelled);
        }
        if next >= limit {
            return Err(Error::Internal(anyhow::anyhow!(
                "the {quality:?} demonstrator kept {} of {} episodes",
                demos.len(),
                next - seed
            )));
        }
        let demo = generate(compiled, quality, next, format!("demo_{}", demos.len() + 1))?;
        next += 1;
        if !quality.lengths().contains(&demo.obs.len())
            || (quality == Quality::Failed && demo.success)
        {
            continue;
        }
        demos.push(demo);
    }
    Ok((demos, (next - seed) as usize))
}
