//! Policies: Act and Control's observations, the rollout numbers of Evaluate and Render,
//! policies and recovered rewards.
use ciql_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::learn::reward;
use crate::store::PolicyRow;

use super::*;

/// An Act request's observations: whole rows of `width` numbers in bounds, at most
/// [`crate::bounds::policies::ACT_ROWS`] of them; their count.
pub fn act_rows(observations: &[f32], width: usize) -> Result<usize> {
    use crate::bounds::policies as b;
    let n = rows("observations", observations, width, "observation", b::OBSERVATION)?;
    b::ACT_ROWS.check(n)
}

/// One Control step's observation: its tick in range and exactly one row of `width`
/// numbers in bounds.
pub fn control_observation(o: &pb::ControlObservation, width: usize) -> Result<()> {
    use crate::bounds::policies as b;
    b::TICK.check_as("observation.tick", o.tick)?;
    let n = rows("observation.values", &o.values, width, "observation", b::OBSERVATION)?;
    if n != 1 {
        return Err(Error::invalid(
            "observation.values",
            format!("{n} observations; a control step takes one"),
        ));
    }
    Ok(())
}

/// The numbers of a rollout request (Evaluate, Policies/Render): episodes (0: `default`)
/// within `episodes`, the horizon (0: None, the env's) within `horizon`, and the first
/// episode seed (unset: the screening's base) within [`crate::bounds::policies::EVAL_SEED`].
pub fn rollout_numbers(
    (asked_episodes, asked_horizon, asked_seed): (u32, u32, Option<u64>),
    default: u32,
    episodes: crate::bounds::Bound<u32>,
    horizon: crate::bounds::Bound<u32>,
) -> Result<(usize, Option<usize>, u64)> {
    let episodes = episodes.check(if asked_episodes == 0 { default } else { asked_episodes })?;
    let horizon = match asked_horizon {
        0 => None,
        h => Some(horizon.check(h)? as usize),
    };
    let seed = crate::bounds::policies::EVAL_SEED
        .check(asked_seed.unwrap_or(crate::learn::protocol::SCREEN_SEED_BASE))?;
    Ok((episodes as usize, horizon, seed))
}

pub fn policy_to_pb(p: &PolicyRow) -> pb::Policy {
    pb::Policy {
        id: p.id,
        job_id: p.job_id.unwrap_or(0),
        name: p.name.clone(),
        algorithm: p.algorithm.clone(),
        env: p.env.clone(),
        observation_size: p.observation_size as u32,
        action_size: p.action_size as u32,
        checkpoints: p
            .checkpoints
            .iter()
            .map(|c| pb::Checkpoint {
                kind: c.kind.clone(),
                step: c.step,
                grasp_success_rate: c.success_rate,
                sha256: c.sha256.clone(),
                bytes: c.bytes,
                tested: c.tested.as_ref().map(evaluation_to_pb),
            })
            .collect(),
        last_evaluation: p.last_evaluation.as_ref().map(evaluation_to_pb),
        created_at: p.created_at.clone(),
    }
}

pub fn alignment_to_pb(a: &reward::Alignment) -> pb::RecoverRewardResponse {
    pb::RecoverRewardResponse {
        rewards: vec![],
        trajectories: a
            .trajectories
            .iter()
            .enumerate()
            .map(|(i, t)| pb::TrajectoryReturn {
                index: i as u32,
                name: t.name.clone(),
                length: t.length as u32,
                discounted_return: t.discounted_return,
            })
            .collect(),
        pearson_return_length: a.pearson_return_length,
    }
}
