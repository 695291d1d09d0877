//! A demonstration in memory: T actions and the T + 1 observations around them (the state
//! before each action, then the one after the last), as the store keeps it since 0006.
use crate::error::{Error, Result};
use crate::sim::Action;

/// One demonstration: its name, T + 1 states of `state_dim` numbers and T actions, with
/// optional per-transition rewards and labels.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Its name, e.g. `demo_7`.
    pub name: String,
    actions: Vec<Action>,
    state_dim: usize,
    /// Row-major (T + 1) x `state_dim`.
    observations: Vec<f64>,
    /// Only a trajectory stored before 0006 whose next states did not follow its states
    /// keeps them here (row-major T x `state_dim`); `None` for every other.
    next_observations: Option<Vec<f64>>,
    /// Per transition, or empty.
    pub rewards: Vec<f64>,
    /// The scene MJCF it was recorded in, when its file carries it.
    pub model_file: Option<String>,
    /// Ground truth per transition where the data come from ciql's scripted demonstrator
    /// (1 purposeful, 0 noise).
    pub labels: Option<Vec<bool>>,
}

impl Trajectory {
    /// A trajectory of `observations` ((T + 1) x `state_dim` numbers) around `actions` (T).
    pub fn new(
        name: String,
        observations: Vec<f64>,
        state_dim: usize,
        actions: Vec<Action>,
    ) -> Result<Self> {
        if state_dim == 0 || observations.len() != (actions.len() + 1) * state_dim {
            return Err(Error::invalid(
                "observations",
                format!(
                    "{name}: {} numbers are not (T + 1) x {state_dim} observations around {} actions",
                    observations.len(),
                    actions.len()
                ),
            ));
        }
        Ok(Self {
            name,
            actions,
            state_dim,
            observations,
            next_observations: None,
            rewards: Vec::new(),
            model_file: None,
            labels: None,
        })
    }

    /// From a file's layout of T states and T next states (`field` names them in errors):
    /// each next state must be the following state, as a trajectory is T + 1 observations in
    /// a row.
    pub fn from_transitions(
        field: &str,
        name: String,
        states: &[f64],
        next_states: &[f64],
        state_dim: usize,
        actions: Vec<Action>,
    ) -> Result<Self> {
        let (t, n) = (actions.len(), state_dim);
        if t == 0 {
            return Err(Error::invalid(field, format!("{name}: empty trajectory (no actions)")));
        }
        if n == 0 || states.len() != t * n || next_states.len() != t * n {
            return Err(Error::invalid(
                field,
                format!(
                    "{name}: {} states and {} next states of {n} numbers for {t} actions",
                    states.len() / n.max(1),
                    next_states.len() / n.max(1)
                ),
            ));
        }
        if let Some(row) = (0..t - 1)
            .find(|&r| next_states[r * n..(r + 1) * n] != states[(r + 1) * n..(r + 2) * n])
        {
            return Err(Error::invalid(
                field,
                format!(
                    "{name}: next_states row {row} is not states row {} (a trajectory is T + 1 observations in a row; split it where it jumps)",
                    row + 1
                ),
            ));
        }
        let mut observations = states.to_vec();
        observations.extend_from_slice(&next_states[(t - 1) * n..]);
        Self::new(name, observations, state_dim, actions)
    }

    /// A trajectory stored before 0006 whose next states did not follow its states: its
    /// `observations` ((T + 1) rows) and its own `next_states` (T rows).
    pub fn with_stored_next_states(mut self, next_states: Vec<f64>) -> Result<Self> {
        if next_states.len() != self.len() * self.state_dim {
            return Err(Error::Internal(anyhow::anyhow!(
                "{}: {} stored next-state numbers for {} actions of {}",
                self.name,
                next_states.len(),
                self.len(),
                self.state_dim
            )));
        }
        self.next_observations = Some(next_states);
        Ok(self)
    }

    pub fn with_rewards(self, rewards: Vec<f64>) -> Self {
        Self { rewards, ..self }
    }

    pub fn with_labels(self, labels: Option<Vec<bool>>) -> Self {
        Self { labels, ..self }
    }

    pub fn with_model_file(self, model_file: Option<String>) -> Self {
        Self { model_file, ..self }
    }

    /// Its T actions.
    pub fn actions(&self) -> &[Action] {
        &self.actions
    }

    /// Numbers per state.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// T, its actions.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Its T + 1 observations, row-major.
    pub fn observations(&self) -> &[f64] {
        &self.observations
    }

    /// The state before each action: T rows.
    pub fn states(&self) -> &[f64] {
        &self.observations[..self.len() * self.state_dim]
    }

    /// The state after each action: T rows.
    pub fn next_states(&self) -> &[f64] {
        self.next_observations.as_deref().unwrap_or(&self.observations[self.state_dim..])
    }

    /// Whether each next state is the following state (all but trajectories stored before
    /// 0006 that jumped).
    pub fn is_continuous(&self) -> bool {
        self.next_observations.is_none()
    }

    /// State `t` (0 <= t < T).
    pub fn state(&self, t: usize) -> &[f64] {
        &self.states()[t * self.state_dim..(t + 1) * self.state_dim]
    }

    /// The state after the last action.
    pub fn final_state(&self) -> &[f64] {
        let t = self.len() - 1;
        &self.next_states()[t * self.state_dim..(t + 1) * self.state_dim]
    }

    /// The state after `k` actions, 0 <= k <= T.
    pub fn state_after(&self, k: usize) -> &[f64] {
        if k < self.len() { self.state(k) } else { self.final_state() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_and_next_states_are_the_observations_shifted_by_one() {
        let obs: Vec<f64> = (0..8).map(f64::from).collect();
        let t = Trajectory::new("d".into(), obs, 2, vec![[0.0; 7]; 3]).unwrap();
        assert_eq!(t.states(), &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(t.next_states(), &[2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
        assert_eq!(
            (t.state(1), t.final_state(), t.state_after(3)),
            (&[2.0, 3.0][..], &[6.0, 7.0][..], &[6.0, 7.0][..])
        );
        let back = Trajectory::from_transitions(
            "f",
            "d".into(),
            t.states(),
            t.next_states(),
            2,
            t.actions().to_vec(),
        )
        .unwrap();
        assert_eq!(back, t);
        assert!(Trajectory::new("d".into(), vec![0.0; 7], 2, vec![[0.0; 7]; 3]).is_err());
    }

    #[test]
    fn next_states_that_jump_are_refused_with_the_row() {
        let states = [0.0, 1.0, 2.0];
        let next = [1.0, 2.5, 3.0];
        let e =
            Trajectory::from_transitions("file", "d".into(), &states, &next, 1, vec![[0.0; 7]; 3])
                .unwrap_err();
        assert!(e.to_string().contains("next_states row 1 is not states row 2"), "{e}");
        let e = Trajectory::from_transitions("file", "d".into(), &[], &[], 1, vec![]).unwrap_err();
        assert!(e.to_string().contains("d: empty trajectory"), "{e}");
        // Stored before 0006, the jump is kept as it was.
        let t =
            Trajectory::new("d".into(), vec![0.0, 1.0, 2.0, 3.0], 1, vec![[0.0; 7]; 3]).unwrap();
        let t = t.with_stored_next_states(next.to_vec()).unwrap();
        assert_eq!(
            (t.states(), t.next_states(), t.is_continuous()),
            (&states[..], &next[..], false)
        );
    }
}
