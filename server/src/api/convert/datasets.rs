//! Datasets: uploads, the structured trajectories, combining, scoring and generating.
use ciql_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::learn::confidence::{ActuatorRule, ConfidenceParams, ConfidenceSummary, HISTOGRAM_BINS};
use crate::sim::registry;
use crate::store::{DatasetInfo, Format};

use super::*;

/// An uploaded trajectory message as the domain's structured trajectory (checked by
/// [`crate::demos::dataset::from_structured`]).
pub fn structured(t: pb::Trajectory) -> crate::demos::dataset::Structured {
    crate::demos::dataset::Structured {
        name: t.name,
        observations: t.observations,
        actions: t.actions,
        rewards: t.rewards,
        labels: t.labels,
    }
}

/// Characters of a dataset's description, at most.
pub const MAX_DESCRIPTION_CHARS: usize = 4096;

/// A free-text description: at most [`MAX_DESCRIPTION_CHARS`] characters.
pub fn description(field: &str, value: &str) -> Result<()> {
    let n = value.chars().count();
    if n > MAX_DESCRIPTION_CHARS {
        return Err(Error::invalid(
            field,
            format!("{n} characters; a description has at most {MAX_DESCRIPTION_CHARS}"),
        ));
    }
    Ok(())
}

/// A row-major batch of `width`-number rows: its row count, refusing empty or ragged input
/// and numbers outside `bound` (non-finite ones included).
pub fn rows(
    field: &str,
    values: &[f32],
    width: usize,
    what: &str,
    bound: crate::bounds::Bound<f32>,
) -> Result<usize> {
    if values.is_empty() {
        return Err(Error::invalid(
            field,
            format!("empty: send at least one {what} of {width} numbers"),
        ));
    }
    if !values.len().is_multiple_of(width) {
        return Err(Error::invalid(
            field,
            format!("{} numbers is not a whole number of {width}-number {what}s", values.len()),
        ));
    }
    if let Some(i) = values.iter().position(|&v| !bound.contains(v)) {
        let reason = if values[i].is_finite() {
            format!("{} is outside {bound}", values[i])
        } else {
            format!("{} is not a finite number", values[i])
        };
        return Err(Error::invalid(format!("{field}[{i}]"), reason));
    }
    Ok(values.len() / width)
}

pub fn format_to_pb(f: Format) -> pb::DatasetFormat {
    match f {
        Format::Hdf5 => pb::DatasetFormat::Hdf5,
        Format::Trajectories => pb::DatasetFormat::Trajectories,
        Format::Combination => pb::DatasetFormat::Combination,
        Format::Generated => pb::DatasetFormat::Generated,
    }
}

pub fn dataset_to_pb(d: &DatasetInfo) -> pb::Dataset {
    let stats = crate::demos::dataset::length_stats(&d.lengths);
    pb::Dataset {
        id: d.id,
        name: d.name.clone(),
        env: d.env.clone(),
        format: format_to_pb(d.format).into(),
        description: d.description.clone(),
        trajectories: stats.trajectories as u32,
        transitions: stats.transitions as u64,
        min_length: stats.min as u32,
        max_length: stats.max as u32,
        mean_length: stats.mean,
        length_histogram: Some(pb::Histogram { edges: stats.edges, counts: stats.counts }),
        labelled: d.labelled,
        sha256: d.content_sha256.clone(),
        created_at: d.created_at.clone(),
        parts: d
            .parts()
            .into_iter()
            .map(|(dataset_id, trajectories)| pb::DatasetPart { dataset_id, trajectories })
            .collect(),
        observation_size: d.observation_size as u32,
        action_size: d.action_size as u32,
    }
}

/// Confidence parameters from a request (unset fields take the defaults); errors name
/// fields inside `prefix`.
pub fn confidence_from_pb(
    p: Option<&pb::ConfidenceParams>,
    prefix: &str,
) -> Result<ConfidenceParams> {
    let p = p.cloned().unwrap_or_default();
    let mut c = ConfidenceParams::default();
    if let Some(t) = p.theta_n_deg {
        c.theta_n_deg = t;
    }
    match (p.mu, p.epsilon) {
        (Some(_), Some(_)) => {
            return Err(Error::invalid(
                format!("{prefix}.epsilon"),
                "give mu or epsilon, not both",
            ));
        }
        (Some(mu), None) => c.mu = mu,
        (None, Some(e)) => {
            c.mu = ConfidenceParams::mu_from_epsilon(e).map_err(|e| e.within(prefix))?
        }
        (None, None) => {}
    }
    let weight = p.actuator_weight.unwrap_or(1.5);
    c.actuator = match p.actuator_rule.as_str() {
        "" | "paper" => match ActuatorRule::PAPER_LIFT {
            ActuatorRule::Reward { grasp_reward, near_reward, near_weight, .. } => {
                ActuatorRule::Reward { grasp_reward, near_reward, weight, near_weight }
            }
            other => other,
        },
        "none" => ActuatorRule::None,
        "distance" => ActuatorRule::Distance { radius: p.actuator_radius.unwrap_or(0.02), weight },
        other => {
            return Err(Error::invalid(
                format!("{prefix}.actuator_rule"),
                format!("{} is not paper, distance or none", crate::error::quote(other)),
            ));
        }
    };
    c.validate().map_err(|e| e.within(prefix))?;
    Ok(c)
}

pub fn confidence_to_pb(c: &ConfidenceParams) -> pb::ConfidenceParams {
    let (rule, weight, radius) = match c.actuator {
        ActuatorRule::None => ("none", None, None),
        ActuatorRule::Reward { weight, .. } => ("paper", Some(weight), None),
        ActuatorRule::Distance { radius, weight } => ("distance", Some(weight), Some(radius)),
    };
    pb::ConfidenceParams {
        theta_n_deg: Some(c.theta_n_deg),
        mu: Some(c.mu),
        epsilon: None,
        actuator_rule: rule.to_owned(),
        actuator_weight: weight,
        actuator_radius: radius,
    }
}

pub fn score_summary_to_pb(
    run_id: i64,
    s: &ConfidenceSummary,
    params: &ConfidenceParams,
) -> pb::ScoreSummary {
    // Bins of width 0.1 over [0, 1], then one for the actuator stage's weights above 1.
    let mut edges: Vec<f64> =
        (0..=HISTOGRAM_BINS).map(|i| i as f64 / HISTOGRAM_BINS as f64).collect();
    edges.push(2.0);
    pb::ScoreSummary {
        run_id,
        transitions: s.transitions as u64,
        alpha: s.alpha,
        noise_fraction: s.noise_fraction,
        histogram: Some(pb::Histogram { edges, counts: s.histogram.clone() }),
        roc_auc: s.roc_auc,
        params: Some(confidence_to_pb(params)),
    }
}

/// An upload's header: its name and description, and the env it names (errors inside
/// `header`).
pub fn upload_header(h: &pb::UploadHeader) -> Result<registry::EnvSpec> {
    name("header.name", &h.name)?;
    description("header.description", &h.description)?;
    registry::spec(&h.env).map_err(|e| e.within("header"))
}

/// A Generate request's own checks: name, description, the env (iiwa-lift-v1, the only
/// one the scripted demonstrator drives), and its quality, count and first seed.
pub fn generate_request(
    r: &pb::GenerateRequest,
) -> Result<(crate::demos::scripted::Quality, usize, u64)> {
    use crate::bounds::datasets as b;
    name("name", &r.name)?;
    description("description", &r.description)?;
    let env = if r.env.is_empty() { "iiwa-lift-v1" } else { r.env.as_str() };
    if registry::spec(env)?.id != "iiwa-lift-v1" {
        return Err(Error::invalid(
            "env",
            format!("{env}: the scripted demonstrator drives iiwa-lift-v1 only"),
        ));
    }
    let quality = crate::demos::scripted::Quality::parse(&r.quality)?;
    Ok((quality, b::GENERATE_COUNT.check(r.count)? as usize, b::GENERATE_SEED.check(r.seed)?))
}

/// A Combine request's own checks (the parts' existence and envs are the store's): a name,
/// a description, 1 to [`crate::bounds::datasets::COMBINE_PARTS`] parts each named once, the
/// total and the seed in range.
pub fn combine_request(r: &pb::CombineRequest) -> Result<()> {
    use crate::bounds::datasets as b;
    name("name", &r.name)?;
    description("description", &r.description)?;
    if r.dataset_ids.is_empty() {
        return Err(Error::invalid("dataset_ids", "name at least one dataset"));
    }
    b::COMBINE_PARTS.check(r.dataset_ids.len())?;
    once("dataset_ids", &r.dataset_ids)?;
    b::COMBINE_TOTAL.check(r.total)?;
    if let Some(seed) = r.seed {
        b::COMBINE_SEED.check(seed)?;
    }
    Ok(())
}
