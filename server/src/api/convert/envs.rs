//! `EnvSpec` to its message.
use ciql_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::sim::registry::{self, EnvSpec};

/// The spec of a `GetEnvRequest`'s id: NOT_FOUND, naming the known ids, for one this build
/// does not simulate.
pub fn known_env(id: &str) -> Result<EnvSpec> {
    if !registry::ENV_IDS.contains(&id) {
        return Err(Error::NotFound(format!(
            "env {}; known: {}",
            crate::error::quote(id),
            registry::ENV_IDS.join(", ")
        )));
    }
    registry::spec(id)
}

/// The spec as the API describes it (every action number is clipped to [-1, 1]).
pub fn env_spec_to_pb(s: &EnvSpec) -> pb::EnvSpec {
    pb::EnvSpec {
        id: s.id.clone(),
        description: s.description.clone(),
        observation_size: s.observation_size as u32,
        observation: s
            .observation_slices
            .iter()
            .map(|o| pb::ObservationSlice {
                name: o.name.clone(),
                start: o.start as u32,
                len: o.len as u32,
                meaning: o.meaning.clone(),
                frame: o.frame.clone(),
                unit: o.unit.clone(),
                robosuite_key: o.robosuite_key.clone(),
            })
            .collect(),
        action_size: s.action_size as u32,
        action: s
            .actions
            .iter()
            .map(|a| pb::ActionComponent {
                name: a.name.clone(),
                meaning: a.meaning.clone(),
                frame: a.frame.clone(),
                unit: a.unit.clone(),
                scale: a.scale,
                low: -1.0,
                high: 1.0,
            })
            .collect(),
        horizon: s.horizon as u32,
        control_hz: s.control_hz,
        physics_timestep_s: s.physics_timestep_s,
        controller: s.controller.clone(),
        robosuite_version: s.robosuite_version.clone(),
        conventions: s.conventions.clone(),
        success: s.success.clone(),
        confidence_eef: s.confidence_eef.clone(),
        confidence_target: s.confidence_target.clone(),
    }
}
