//! Checks a set of demonstrations against an environment before it is stored, and the
//! statistics a dataset reports. Field names in errors are the request's own paths
//! (`trajectories[2].observations`), so a caller can find what it sent wrong.
use serde::{Deserialize, Serialize};

use super::Trajectory;
use crate::bounds::Bound;
use crate::error::{Error, Result};
use crate::sim::registry::EnvSpec;

/// Limits on what one upload may hold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Actions per trajectory, at most.
    pub max_trajectory_length: usize,
    /// Trajectories per dataset, at most.
    pub max_trajectories: usize,
    /// Transitions per dataset (all trajectories together), at most.
    pub max_transitions: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_trajectory_length: 10_000,
            max_trajectories: 100_000,
            max_transitions: 1_000_000,
        }
    }
}

impl Limits {
    /// Checks a dataset's size as declared (before its arrays are read): `trajectories`
    /// counted so far, `transitions` over all of them.
    pub fn check_size(&self, trajectories: usize, transitions: usize) -> Result<()> {
        if trajectories > self.max_trajectories {
            return Err(Error::ResourceExhausted(format!(
                "{trajectories} trajectories, over the limit of {}",
                self.max_trajectories
            )));
        }
        if transitions > self.max_transitions {
            return Err(Error::ResourceExhausted(format!(
                "{transitions} transitions, over the limit of {} per dataset (--max-dataset-transitions)",
                self.max_transitions
            )));
        }
        Ok(())
    }
}

/// A trajectory as a live recorder sends it: T + 1 observations, T actions, and optional
/// T rewards and labels. Converted to a [`Trajectory`] by [`from_structured`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Structured {
    pub name: String,
    pub observations: Vec<f64>,
    pub actions: Vec<f64>,
    pub rewards: Vec<f64>,
    pub labels: Vec<bool>,
}

/// Every stored number of a trajectory: finite and within the bounds Act and RecoverReward
/// take (a number outside them trains networks into overflow and NaN).
const OBSERVATION: Bound<f32> = crate::bounds::policies::OBSERVATION;
const ACTION: Bound<f32> = crate::bounds::policies::ACTION;
/// Rewards stored with an upload (reported, never learned from), under the same bound.
const REWARD: Bound<f32> = Bound::closed("rewards", -1.0e6, 1.0e6);

/// The first number of `values` (rows of `width` numbers, named by `names`) outside
/// `bound`: its index and "step S, NAME[k]: V is outside [..]".
fn outside(
    values: &[f64],
    width: usize,
    names: &[(String, usize)],
    bound: Bound<f32>,
) -> Option<(usize, String)> {
    let (min, max) = (f64::from(bound.min), f64::from(bound.max));
    let i = values.iter().position(|&v| !(v.is_finite() && v >= min && v <= max))?;
    let (step, col) = (i / width.max(1), i % width.max(1));
    let mut start = 0;
    let mut slice = format!("number {col}");
    for (name, len) in names {
        if (start..start + len).contains(&col) {
            slice = if *len == 1 { name.clone() } else { format!("{name}[{}]", col - start) };
            break;
        }
        start += len;
    }
    let v = values[i];
    let why = if v.is_finite() {
        format!("{v:e} is outside {bound}")
    } else {
        format!("{v} is not a finite number")
    };
    Some((i, format!("step {step}, {slice}: {why}")))
}

/// Named runs of a row's numbers: (name, how many).
type Names = Vec<(String, usize)>;

/// The names of the observation's and the action's numbers, slice by slice.
fn names(spec: &EnvSpec) -> (Names, Names) {
    let obs = spec.observation_slices.iter().map(|s| (s.name.clone(), s.len)).collect();
    let act = spec.actions.iter().map(|a| (a.name.clone(), 1)).collect();
    (obs, act)
}

/// Checks a trajectory's numbers (observations, actions, rewards) against the bounds; the
/// error of the first number outside names its array and index (`observations[57]`) and,
/// in its reason, its step and slice.
fn check_numbers(
    spec: &EnvSpec,
    observations: &[f64],
    actions: &[f64],
    rewards: &[f64],
    error: &dyn Fn(&str, String) -> Error,
) -> Result<()> {
    let (obs, act) = names(spec);
    let reward = [("reward".to_owned(), 1)];
    for (what, values, width, names, bound) in [
        ("observations", observations, spec.observation_size, &obs[..], OBSERVATION),
        ("actions", actions, spec.action_size, &act[..], ACTION),
        ("rewards", rewards, 1, &reward[..], REWARD),
    ] {
        if let Some((i, why)) = outside(values, width, names, bound) {
            return Err(error(&format!("{what}[{i}]"), why));
        }
    }
    Ok(())
}

/// Checks trajectory `index` of a structured upload and converts it.
pub fn from_structured(
    index: usize,
    t: Structured,
    spec: &EnvSpec,
    limits: &Limits,
) -> Result<Trajectory> {
    let field = |name: &str| format!("trajectories[{index}].{name}");
    let (o, a) = (spec.observation_size, spec.action_size);
    if t.actions.is_empty() {
        return Err(Error::invalid(
            field("actions"),
            "empty trajectory: at least one action is needed",
        ));
    }
    if !t.actions.len().is_multiple_of(a) {
        return Err(Error::invalid(
            field("actions"),
            format!(
                "{} numbers is not a whole number of {a}-number actions ({})",
                t.actions.len(),
                spec.id
            ),
        ));
    }
    let len = t.actions.len() / a;
    if len > limits.max_trajectory_length {
        return Err(Error::ResourceExhausted(format!(
            "{}: {len} actions, over the limit of {}",
            field("actions"),
            limits.max_trajectory_length
        )));
    }
    if !t.observations.len().is_multiple_of(o) {
        return Err(Error::invalid(
            field("observations"),
            format!(
                "{} numbers is not a whole number of {o}-number observations ({})",
                t.observations.len(),
                spec.id
            ),
        ));
    }
    let rows = t.observations.len() / o;
    if rows != len + 1 {
        return Err(Error::invalid(
            field("observations"),
            format!(
                "ragged trajectory: {rows} observations for {len} actions (T actions need T + 1 observations)"
            ),
        ));
    }
    if !t.rewards.is_empty() && t.rewards.len() != len {
        return Err(Error::invalid(
            field("rewards"),
            format!("ragged trajectory: {} rewards for {len} actions", t.rewards.len()),
        ));
    }
    if !t.labels.is_empty() && t.labels.len() != len {
        return Err(Error::invalid(
            field("labels"),
            format!("ragged trajectory: {} labels for {len} actions", t.labels.len()),
        ));
    }
    check_numbers(spec, &t.observations, &t.actions, &t.rewards, &|what, why| {
        Error::invalid(field(what), why)
    })?;
    let name = if t.name.is_empty() { format!("demo_{}", index + 1) } else { t.name };
    let actions = t.actions.chunks_exact(a).map(|c| std::array::from_fn(|i| c[i])).collect();
    Ok(Trajectory::new(name, t.observations, o, actions)
        .map_err(|e| e.within(&format!("trajectories[{index}]")))?
        .with_rewards(t.rewards)
        .with_labels((!t.labels.is_empty()).then_some(t.labels)))
}

/// Checks demonstrations read from a file against `spec`: the observation size must be the
/// env's (FAILED_PRECONDITION otherwise: the file and the env disagree), every number
/// finite, lengths within the limits.
pub fn check_recorded(demos: &[Trajectory], spec: &EnvSpec, limits: &Limits) -> Result<()> {
    if demos.is_empty() {
        return Err(Error::invalid(
            "chunk",
            "the file holds no demonstrations (no data/demo_N groups)",
        ));
    }
    limits.check_size(demos.len(), demos.iter().map(Trajectory::len).sum())?;
    for d in demos {
        if d.state_dim() != spec.observation_size {
            let hint = if d.state_dim() == 40 {
                " (this looks like a file of MuJoCo states, .sim.hdf5; upload the observations, .obs.hdf5)"
            } else {
                ""
            };
            return Err(Error::FailedPrecondition(format!(
                "dataset and env disagree: {} has states of {} numbers, {} observations have {}{hint}",
                d.name,
                d.state_dim(),
                spec.id,
                spec.observation_size
            )));
        }
        if d.is_empty() {
            return Err(Error::invalid("chunk", format!("{}: empty trajectory", d.name)));
        }
        if d.len() > limits.max_trajectory_length {
            return Err(Error::ResourceExhausted(format!(
                "{}: {} actions, over the limit of {}",
                d.name,
                d.len(),
                limits.max_trajectory_length
            )));
        }
        if !d.rewards.is_empty() && d.rewards.len() != d.len() {
            return Err(Error::invalid(
                "chunk",
                format!(
                    "{}: ragged trajectory: {} rewards for {} actions",
                    d.name,
                    d.rewards.len(),
                    d.len()
                ),
            ));
        }
        let actions: Vec<f64> = d.actions().iter().flatten().copied().collect();
        check_numbers(spec, d.observations(), &actions, &d.rewards, &|what, why| {
            Error::invalid("chunk", format!("{}/{what}: {why}", crate::error::quote(&d.name)))
        })?;
    }
    Ok(())
}

/// Lengths of a dataset's trajectories, summarised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LengthStats {
    pub trajectories: usize,
    pub transitions: usize,
    pub min: usize,
    pub max: usize,
    pub mean: f64,
    /// Bin edges (bins + 1 of them) and counts; the last bin is closed.
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
}

/// Bins of the length histogram.
pub const LENGTH_BINS: usize = 10;

pub fn length_stats(lengths: &[usize]) -> LengthStats {
    let n = lengths.len();
    let transitions: usize = lengths.iter().sum();
    let (min, max) =
        (lengths.iter().copied().min().unwrap_or(0), lengths.iter().copied().max().unwrap_or(0));
    // Integer-friendly bins: at least one action wide.
    let width = ((max - min) as f64 / LENGTH_BINS as f64).max(1.0);
    let edges: Vec<f64> = (0..=LENGTH_BINS).map(|i| min as f64 + width * i as f64).collect();
    let mut counts = vec![0u64; LENGTH_BINS];
    for &l in lengths {
        let bin = (((l - min) as f64 / width) as usize).min(LENGTH_BINS - 1);
        counts[bin] += 1;
    }
    LengthStats {
        trajectories: n,
        transitions,
        min,
        max,
        mean: if n == 0 { 0.0 } else { transitions as f64 / n as f64 },
        edges,
        counts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> EnvSpec {
        crate::sim::registry::spec("iiwa-lift-v1").unwrap()
    }

    fn structured(len: usize) -> Structured {
        Structured {
            name: String::new(),
            observations: vec![0.1; (len + 1) * 50],
            actions: vec![0.0; len * 7],
            rewards: vec![0.0; len],
            labels: vec![],
        }
    }

    #[test]
    fn a_structured_trajectory_becomes_states_and_next_states() {
        let mut t = structured(3);
        t.observations = (0..200).map(f64::from).collect();
        let d = from_structured(4, t, &spec(), &Limits::default()).unwrap();
        assert_eq!((d.name.as_str(), d.len(), d.state_dim()), ("demo_5", 3, 50));
        assert_eq!(d.state(1)[0], 50.0);
        assert_eq!(d.final_state()[0], 150.0);
        assert_eq!(d.next_states()[0], 50.0);
    }

    #[test]
    fn bad_trajectories_name_their_field() {
        let limits = Limits { max_trajectory_length: 5, ..Limits::default() };
        let cases: Vec<(Structured, &str)> = vec![
            (Structured { actions: vec![], ..structured(1) }, "trajectories[0].actions"),
            (Structured { actions: vec![0.0; 8], ..structured(1) }, "trajectories[0].actions"),
            (
                Structured { observations: vec![0.0; 49], ..structured(1) },
                "trajectories[0].observations",
            ),
            (
                Structured { observations: vec![0.0; 150], ..structured(1) },
                "trajectories[0].observations",
            ),
            (Structured { rewards: vec![0.0; 2], ..structured(1) }, "trajectories[0].rewards"),
            (Structured { labels: vec![true; 3], ..structured(1) }, "trajectories[0].labels"),
            (
                Structured {
                    observations: {
                        let mut o = vec![0.0; 100];
                        o[57] = f64::NAN;
                        o
                    },
                    ..structured(1)
                },
                "trajectories[0].observations[57]",
            ),
            (
                Structured { actions: vec![f64::INFINITY; 7], ..structured(1) },
                "trajectories[0].actions[0]",
            ),
            (
                Structured {
                    observations: {
                        let mut o = vec![0.0; 100];
                        o[53] = 1e30;
                        o
                    },
                    ..structured(1)
                },
                "trajectories[0].observations[53]",
            ),
            (
                Structured {
                    actions: {
                        let mut a = vec![0.0; 7];
                        a[6] = -1e300;
                        a
                    },
                    ..structured(1)
                },
                "trajectories[0].actions[6]",
            ),
            (Structured { rewards: vec![1e300], ..structured(1) }, "trajectories[0].rewards[0]"),
        ];
        let huge = Structured {
            observations: {
                let mut o = vec![0.0; 100];
                o[53] = 1e30;
                o
            },
            ..structured(1)
        };
        match from_structured(0, huge, &spec(), &limits) {
            Err(Error::InvalidArgument { reason, .. }) => {
                assert_eq!(reason, "step 1, cube_quat[0]: 1e30 is outside [-1000000, 1000000]")
            }
            other => panic!("{other:?}"),
        }
        for (t, want) in cases {
            match from_structured(0, t, &spec(), &limits) {
                Err(Error::InvalidArgument { field, .. }) => assert_eq!(field, want),
                other => panic!("{want}: {other:?}"),
            }
        }
        assert!(matches!(
            from_structured(0, structured(6), &spec(), &limits),
            Err(Error::ResourceExhausted(_))
        ));
    }

    #[test]
    fn recorded_states_of_the_wrong_size_disagree_with_the_env() {
        let d = Trajectory::new("sim".into(), vec![0.0; 3 * 40], 40, vec![[0.0; 7]; 2]).unwrap();
        let e = check_recorded(&[d], &spec(), &Limits::default()).unwrap_err();
        assert!(matches!(&e, Error::FailedPrecondition(m) if m.contains("MuJoCo states")), "{e}");
    }

    #[test]
    fn length_histogram_covers_every_trajectory() {
        let s = length_stats(&[100, 110, 150, 200]);
        assert_eq!((s.min, s.max, s.transitions), (100, 200, 560));
        assert_eq!(s.counts.iter().sum::<u64>(), 4);
        assert_eq!(s.counts[0], 1);
        assert_eq!(s.counts[9], 1);
        assert_eq!(s.edges.len(), 11);
        let one = length_stats(&[7]);
        assert_eq!(one.counts[0], 1);
    }
}
