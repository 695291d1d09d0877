//! Conversions between ciql.v1 messages and domain types, each written once. Checks that
//! need only the request happen here, with the request's field names in the errors.
use crate::learn::precision::PrecisionSetting;
use ciql_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::jobs::plan::JobRequest;
use crate::jobs::{Event, JobState};
use crate::learn::confidence::{ActuatorRule, ConfidenceParams, ConfidenceSummary, HISTOGRAM_BINS};
use crate::learn::learner::{FilterForm, Init, UpdateMetrics};
use crate::learn::objectives::{Algorithm, Chi2Weighting};
use crate::learn::train::{Evaluation, TrainConfig, WarmupPolicy};
use crate::sim::registry;
use crate::store::{DatasetInfo, EventRow, Format, JobRow, PolicyRow};

/// A name users pick: 1 to 100 of letters, digits, '.', '_', '-'.
pub fn name(field: &str, value: &str) -> Result<()> {
    if value.is_empty() || value.len() > 100 {
        return Err(Error::invalid(field, format!("{value:?}: a name has 1 to 100 characters")));
    }
    if let Some(c) =
        value.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')))
    {
        return Err(Error::invalid(
            field,
            format!("{value:?}: {c:?} is not a letter, digit, '.', '_' or '-'"),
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
                format!("{other:?} is not paper, distance or none"),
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

/// The learner's whole configuration from a job request: the preset, then every field set.
/// Every value is checked against its bound ([`crate::bounds::train`]) by
/// `TrainConfig::validate`; widths are converted with checks, never truncated. Returns it
/// with the progress-report interval.
/// A CreateJob request as the domain's [`JobRequest`]: names, env, device, confidence,
/// settings and seeds checked (the datasets are the planner's to check).
pub fn job_request(r: &pb::CreateJobRequest) -> Result<JobRequest> {
    let algorithm = Algorithm::parse(&r.algorithm)?;
    if !r.name.is_empty() {
        name("name", &r.name)?;
    }
    let env = (!r.env.is_empty()).then(|| registry::spec(&r.env).map(|s| s.id)).transpose()?;
    let device = if r.device.is_empty() { "cpu".to_owned() } else { r.device.clone() };
    crate::learn::parse_device(&device)?;
    let confidence = confidence_from_pb(r.confidence.as_ref(), "confidence")?;
    let seeds = if r.seeds.is_empty() { vec![0] } else { r.seeds.clone() };
    crate::bounds::train::SEEDS.check(seeds.len())?;
    let settings = r.settings.clone().unwrap_or_default();
    let (config, report_every) = train_config(algorithm, &settings, confidence, seeds[0])?;
    Ok(JobRequest {
        name: r.name.clone(),
        algorithm,
        dataset_ids: r.dataset_ids.clone(),
        env,
        device,
        config,
        report_every,
        seeds,
    })
}

pub fn train_config(
    algorithm: Algorithm,
    s: &pb::TrainSettings,
    confidence: ConfidenceParams,
    seed: u64,
) -> Result<(TrainConfig, u64)> {
    // u64 and u32 settings become usize on the 64-bit targets ciqld builds for; saturate
    // rather than wrap anywhere else, so that the bound refuses them.
    let size = |v: u64| usize::try_from(v).unwrap_or(usize::MAX);
    let mut c = TrainConfig::preset(&s.preset, algorithm).map_err(|e| e.within("settings"))?;
    let mut learner = c.learner.clone();
    learner.batch = s.batch.map_or(learner.batch, |v| size(v.into()));
    if !s.hidden.is_empty() {
        learner.hidden = s.hidden.iter().map(|&h| i64::from(h)).collect();
    }
    learner.critic_lr = s.critic_lr.unwrap_or(learner.critic_lr);
    learner.actor_lr = s.actor_lr.unwrap_or(learner.actor_lr);
    learner.alpha_ent = s.alpha_ent.unwrap_or(learner.alpha_ent);
    learner.gamma = s.gamma.unwrap_or(learner.gamma);
    learner.tau = s.tau.unwrap_or(learner.tau);
    learner.learn_temperature = s.learn_temperature.unwrap_or(learner.learn_temperature);
    learner.twin_critic = s.twin_critic.unwrap_or(learner.twin_critic);
    learner.lambda_min = s.lambda_min.unwrap_or(learner.lambda_min);
    if !s.init.is_empty() {
        learner.init = Init::parse(&s.init).map_err(|e| e.within("settings"))?;
    }
    if !s.ciqle_chi2.is_empty() {
        learner.ciqle_chi2 =
            Chi2Weighting::parse(&s.ciqle_chi2).map_err(|e| e.within("settings"))?;
    }
    if !s.filter.is_empty() {
        learner.filter = FilterForm::parse(&s.filter).map_err(|e| e.within("settings"))?;
    }
    c.learner = learner;
    c.confidence = confidence;
    c.seed = seed;
    c.updates = s.updates.map_or(c.updates, size);
    c.warmup_steps = s.warmup_steps.map_or(c.warmup_steps, size);
    c.env_steps_per_update =
        s.env_steps_per_update.map_or(c.env_steps_per_update, |v| size(v.into()));
    c.agent_buffer = s.agent_buffer.map_or(c.agent_buffer, size);
    c.train_horizon = s.train_horizon.map_or(c.train_horizon, |v| size(v.into()));
    if !s.warmup_policy.is_empty() {
        c.warmup_policy =
            WarmupPolicy::parse(&s.warmup_policy).map_err(|e| e.within("settings"))?;
    }
    c.distinct_agent_batches = s.distinct_agent_batches.unwrap_or(c.distinct_agent_batches);
    c.screen_every = s.screen_every.map_or(c.screen_every, size);
    c.screen_episodes = s.screen_episodes.map_or(c.screen_episodes, |v| size(v.into()));
    c.screen_horizon = s.screen_horizon.map_or(c.screen_horizon, |v| size(v.into()));
    c.keep_top = s.keep_top.map_or(c.keep_top, |v| size(v.into()));
    c.test_episodes = s.test_episodes.map_or(c.test_episodes, |v| size(v.into()));
    c.test_seeds = s.test_seeds.map_or(c.test_seeds, |v| size(v.into()));
    c.test_horizon = s.test_horizon.map_or(c.test_horizon, |v| size(v.into()));
    c.checkpoint_every = s.checkpoint_every.map_or(c.checkpoint_every, size);
    c.lr_end_factor = s.lr_end_factor.unwrap_or(c.lr_end_factor);
    c.precision = PrecisionSetting::parse(&s.precision).map_err(|e| e.within("settings"))?;
    c.overlap = s.overlap.unwrap_or(c.overlap);
    c.validate().map_err(|e| e.within("settings"))?;
    let report_every = crate::bounds::train::REPORT_EVERY
        .check(s.report_every.unwrap_or(100))
        .map_err(|e| e.within("settings"))?;
    Ok((c, report_every))
}

pub fn evaluation_to_pb(e: &Evaluation) -> pb::Evaluation {
    let ((grasp_ci95_low, grasp_ci95_high), (lift_ci95_low, lift_ci95_high)) =
        (e.grasp_ci95(), e.lift_ci95());
    pb::Evaluation {
        episodes: e.episodes as u32,
        grasp_success_rate: e.grasp_success_rate,
        lift_success_rate: e.lift_success_rate,
        mean_episode_length: e.mean_episode_length,
        mean_table_touches: e.mean_table_touches,
        grasp_ci95_low,
        grasp_ci95_high,
        lift_ci95_low,
        lift_ci95_high,
    }
}

pub fn state_to_pb(s: JobState) -> pb::JobState {
    match s {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Succeeded => pb::JobState::Succeeded,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

pub fn state_from_pb(field: &str, s: i32) -> Result<JobState> {
    match pb::JobState::try_from(s) {
        Ok(pb::JobState::Queued) => Ok(JobState::Queued),
        Ok(pb::JobState::Running) => Ok(JobState::Running),
        Ok(pb::JobState::Succeeded) => Ok(JobState::Succeeded),
        Ok(pb::JobState::Failed) => Ok(JobState::Failed),
        Ok(pb::JobState::Cancelled) => Ok(JobState::Cancelled),
        _ => Err(Error::invalid(field, format!("{s} is not a job state"))),
    }
}

pub fn job_to_pb(j: &JobRow) -> pb::Job {
    pb::Job {
        id: j.id,
        name: j.name.clone(),
        state: state_to_pb(j.state).into(),
        algorithm: j.algorithm.clone(),
        env: j.env.clone(),
        dataset_ids: j.dataset_ids.clone(),
        seed: j.seed,
        device: j.device.clone(),
        config_json: serde_json::to_string(&j.config).expect("settings serialise"),
        step: j.step,
        updates: j.updates,
        attempts: j.attempts,
        last_evaluation: j.last_evaluation.as_ref().map(evaluation_to_pb),
        best_grasp_success_rate: j.best_success,
        message: j.message.clone(),
        policy_id: j.policy_id.unwrap_or(0),
        last_seq: j.last_seq,
        created_at: j.created_at.clone(),
        started_at: j.started_at.clone().unwrap_or_default(),
        finished_at: j.finished_at.clone().unwrap_or_default(),
        cancel_requested: j.cancel_requested,
        best_tested: j.best_tested.as_ref().map(evaluation_to_pb),
        best_step: j.best_step,
    }
}

fn losses_to_pb(m: &UpdateMetrics) -> pb::UpdateLosses {
    pb::UpdateLosses {
        critic_loss: m.critic_loss,
        expert_term: m.expert_term,
        value_term: m.value_term,
        chi2_term: m.chi2_term,
        noise_term: m.noise_term,
        actor_loss: m.actor_loss,
        alpha_ent: m.alpha_ent,
    }
}

pub fn event_to_pb(e: &EventRow) -> Result<pb::JobEvent> {
    use pb::job_event::Body;
    let body = match e.body.clone() {
        Event::Started { attempt, resumed_from_step, precision, overlap, threads } => {
            Body::Started(pb::JobStarted {
                attempt,
                resumed_from_step,
                precision: precision.map(|p| p.name().to_owned()).unwrap_or_default(),
                overlap,
                threads,
            })
        }
        Event::Progress { step, updates, losses, updates_per_sec, eta_s } => {
            Body::Progress(pb::JobProgress {
                step,
                updates,
                losses: Some(losses_to_pb(&losses)),
                updates_per_sec,
                eta_s,
            })
        }
        Event::Evaluated { step, evaluation } => Body::Evaluated(pb::JobEvaluated {
            step,
            evaluation: Some(evaluation_to_pb(&evaluation)),
        }),
        Event::Screened { step, evaluation, kept } => Body::Screened(pb::JobScreened {
            step,
            evaluation: Some(evaluation_to_pb(&evaluation)),
            kept,
        }),
        Event::Tested { step, last, evaluation, seeds } => Body::Tested(pb::JobTested {
            step,
            last,
            evaluation: Some(evaluation_to_pb(&evaluation)),
            seeds: seeds.iter().map(evaluation_to_pb).collect(),
        }),
        Event::Checkpoint { step, kind } => Body::Checkpoint(pb::CheckpointSaved { step, kind }),
        Event::Finished { state, message, policy_id } => Body::Finished(pb::JobFinished {
            state: state_to_pb(state).into(),
            message,
            policy_id: policy_id.unwrap_or(0),
        }),
    };
    Ok(pb::JobEvent { job_id: e.job_id, seq: e.seq, at: e.at.clone(), body: Some(body) })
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
