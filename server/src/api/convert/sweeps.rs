//! Sweeps: the grid a sweep request asks for.
use ciql_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::jobs::sweep::SweepRequest;
use crate::learn::objectives::Algorithm;

use super::*;

/// A CreateSweep request as the domain's [`SweepRequest`]: each axis and the shared
/// fields checked with the request's field names (the grid is the planner's to check).
pub fn sweep_request(r: &pb::CreateSweepRequest) -> Result<SweepRequest> {
    name("name", &r.name)?;
    if r.algorithms.is_empty() {
        return Err(Error::invalid("algorithms", "name at least one algorithm"));
    }
    let axis = crate::bounds::sweeps::AXIS;
    axis.check_as("algorithms", r.algorithms.len())?;
    axis.check_as("dataset_ids", r.dataset_ids.len().max(1))?;
    axis.check_as("theta_n_deg", r.theta_n_deg.len().max(1))?;
    let algorithms = r
        .algorithms
        .iter()
        .enumerate()
        .map(|(i, a)| {
            Algorithm::parse(a).map_err(|_| {
                Error::invalid(
                    format!("algorithms[{i}]"),
                    format!(
                        "{} is not one of iq-learn, iq-learn-filter, ciql-e, ciql-a",
                        crate::error::quote(a)
                    ),
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    if r.dataset_ids.is_empty() {
        return Err(Error::invalid("dataset_ids", "name at least one dataset (or combination)"));
    }
    let confidence = confidence_from_pb(r.confidence.as_ref(), "confidence")?;
    let theta_n_deg =
        if r.theta_n_deg.is_empty() { vec![confidence.theta_n_deg] } else { r.theta_n_deg.clone() };
    for (i, &t) in theta_n_deg.iter().enumerate() {
        crate::bounds::confidence::THETA_N_DEG.check_as(&format!("theta_n_deg[{i}]"), t)?;
    }
    let seeds = seeds(&r.seeds, axis)?;
    once("algorithms", &r.algorithms)?;
    once("dataset_ids", &r.dataset_ids)?;
    once("theta_n_deg", &theta_n_deg)?;
    once("seeds", &seeds)?;
    let (env, device) = env_and_device(&r.env, &r.device)?;
    let (overrides, report_every) = train_settings(&r.settings.clone().unwrap_or_default())?;
    Ok(SweepRequest {
        name: r.name.clone(),
        algorithms,
        dataset_ids: r.dataset_ids.clone(),
        theta_n_deg,
        seeds,
        env,
        device,
        overrides,
        confidence,
        report_every,
    })
}
