//! Conversions between ciql.v1 messages and domain types, each written once. Checks that
//! need only the request happen here, with the request's field names in the errors.
use ciql_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::jobs::pace::Pace;
use crate::jobs::plan::JobRequest;
use crate::jobs::sweep::SweepRequest;
use crate::jobs::{Event, JobState};
use crate::learn::confidence::{ActuatorRule, ConfidenceParams, ConfidenceSummary, HISTOGRAM_BINS};
use crate::learn::learner::{FilterForm, Init, UpdateMetrics};
use crate::learn::objectives::{Algorithm, Chi2Weighting};
use crate::learn::overrides::Overrides;
use crate::learn::precision::PrecisionSetting;
use crate::learn::reward;
use crate::learn::train::{Evaluation, WarmupPolicy};
use crate::sim::registry;
use crate::store::{DatasetInfo, EventRow, Format, JobRow, PolicyRow};

/// A name users pick: 1 to 100 of letters, digits, '.', '_', '-'.
pub fn name(field: &str, value: &str) -> Result<()> {
    if value.is_empty() || value.len() > 100 {
        return Err(Error::invalid(
            field,
            format!(
                "{}: a name has 1 to 100 characters, not {}",
                crate::error::quote(value),
                value.chars().count()
            ),
        ));
    }
    if let Some(c) =
        value.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')))
    {
        return Err(Error::invalid(
            field,
            format!(
                "{}: {} is not a letter, digit, '.', '_' or '-'",
                crate::error::quote(value),
                crate::error::quote(&c.to_string())
            ),
        ));
    }
    Ok(())
}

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

/// A ListJobs request as the store's filter: known states (at most five), a known
/// algorithm, a limit in range.
pub fn job_filter(r: &pb::ListJobsRequest) -> Result<crate::store::JobFilter> {
    use crate::bounds::jobs as b;
    b::LIST_STATES.check(r.states.len())?;
    let states = r
        .states
        .iter()
        .enumerate()
        .map(|(i, &s)| state_from_pb(&format!("states[{i}]"), s))
        .collect::<Result<Vec<_>>>()?;
    if !r.algorithm.is_empty() {
        Algorithm::parse(&r.algorithm)?;
    }
    Ok(crate::store::JobFilter {
        states,
        algorithm: (!r.algorithm.is_empty()).then(|| r.algorithm.clone()),
        dataset_id: (r.dataset_id != 0).then_some(r.dataset_id),
        limit: b::LIST_LIMIT.check(r.limit)?,
    })
}

/// A CreateJob request as the domain's [`JobRequest`]: names, env, device, confidence,
/// settings and seeds checked (the datasets are the planner's to check).
pub fn job_request(r: &pb::CreateJobRequest) -> Result<JobRequest> {
    let algorithm = Algorithm::parse(&r.algorithm)?;
    if !r.name.is_empty() {
        name("name", &r.name)?;
    }
    let (env, device) = env_and_device(&r.env, &r.device)?;
    let confidence = confidence_from_pb(r.confidence.as_ref(), "confidence")?;
    if !r.dataset_ids.is_empty() {
        crate::bounds::train::DATASET_IDS.check(r.dataset_ids.len())?;
    }
    let seeds = seeds(&r.seeds, crate::bounds::train::SEEDS)?;
    let (overrides, report_every) = train_settings(&r.settings.clone().unwrap_or_default())?;
    let config =
        overrides.apply(algorithm, confidence, seeds[0]).map_err(|e| e.within("settings"))?;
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

/// A request's training seeds (none: seed 0), each within [`crate::bounds::train::SEED`]
/// (the stores keep them in signed 64-bit columns), at most `count` of them.
fn seeds(asked: &[u64], count: crate::bounds::Bound<usize>) -> Result<Vec<u64>> {
    if asked.is_empty() {
        return Ok(vec![0]);
    }
    count.check_as("seeds", asked.len())?;
    for (i, &seed) in asked.iter().enumerate() {
        crate::bounds::train::SEED.check_as(&format!("seeds[{i}]"), seed)?;
    }
    Ok(asked.to_vec())
}

/// Refuses a grid axis that names a value twice (the sweep would train identical jobs and
/// its report could not tell their cells apart), naming the field and the value.
pub fn once<T: PartialEq + std::fmt::Debug>(field: &str, values: &[T]) -> Result<()> {
    for (i, v) in values.iter().enumerate() {
        if let Some(first) = values[..i].iter().position(|w| w == v) {
            let debug = format!("{v:?}");
            // Strings are quoted (and cut, escaped); numbers are shown as they are.
            let shown = if debug.starts_with('"') {
                crate::error::quote(debug.trim_matches('"'))
            } else {
                debug
            };
            return Err(Error::invalid(
                format!("{field}[{i}]"),
                format!("{shown} is named twice (also at {field}[{first}]); name each value once"),
            ));
        }
    }
    Ok(())
}

/// The env a request names (`None`: its datasets') and its device (`cpu` when empty).
fn env_and_device(env: &str, device: &str) -> Result<(Option<String>, String)> {
    let env = (!env.is_empty()).then(|| registry::spec(env).map(|s| s.id)).transpose()?;
    let device = if device.is_empty() { "cpu".to_owned() } else { device.to_owned() };
    crate::learn::parse_device(&device)?;
    Ok((env, device))
}

/// A job's `TrainSettings` as the domain's [`Overrides`] and the progress-report interval.
/// Unset fields (and empty names) keep the preset's values; u64 and u32 settings saturate
/// into usize rather than wrap, so that the bounds refuse them. Errors name
/// `settings.FIELD`.
pub fn train_settings(s: &pb::TrainSettings) -> Result<(Overrides, u64)> {
    let size = |v: u64| usize::try_from(v).unwrap_or(usize::MAX);
    let small = |v: Option<u32>| v.map(|v| size(v.into()));
    let large = |v: Option<u64>| v.map(size);
    fn named<T>(s: &str, parse: fn(&str) -> Result<T>) -> Result<Option<T>> {
        if s.is_empty() { Ok(None) } else { parse(s).map(Some).map_err(|e| e.within("settings")) }
    }
    let overrides = Overrides {
        preset: s.preset.clone(),
        updates: large(s.updates),
        batch: small(s.batch),
        hidden: (!s.hidden.is_empty()).then(|| s.hidden.iter().map(|&h| i64::from(h)).collect()),
        critic_lr: s.critic_lr,
        actor_lr: s.actor_lr,
        alpha_ent: s.alpha_ent,
        gamma: s.gamma,
        tau: s.tau,
        learn_temperature: s.learn_temperature,
        twin_critic: s.twin_critic,
        lambda_min: s.lambda_min,
        init: named(&s.init, Init::parse)?,
        ciqle_chi2: named(&s.ciqle_chi2, Chi2Weighting::parse)?,
        filter: named(&s.filter, FilterForm::parse)?,
        warmup_steps: large(s.warmup_steps),
        warmup_policy: named(&s.warmup_policy, WarmupPolicy::parse)?,
        env_steps_per_update: small(s.env_steps_per_update),
        agent_buffer: large(s.agent_buffer),
        distinct_agent_batches: s.distinct_agent_batches,
        train_horizon: small(s.train_horizon),
        screen_every: large(s.screen_every),
        screen_episodes: small(s.screen_episodes),
        screen_horizon: small(s.screen_horizon),
        keep_top: small(s.keep_top),
        patience: large(s.patience),
        test_episodes: small(s.test_episodes),
        test_seeds: small(s.test_seeds),
        test_horizon: small(s.test_horizon),
        checkpoint_every: large(s.checkpoint_every),
        lr_end_factor: s.lr_end_factor,
        lr_decay_updates: large(s.lr_decay_updates),
        precision: named(&s.precision, PrecisionSetting::parse)?,
        overlap: s.overlap,
        actor_polyak: s.actor_polyak,
        actor_every: small(s.actor_every),
        bc_weight: s.bc_weight,
        grad_penalty: s.grad_penalty,
        policy_chi2: s.policy_chi2,
        bounded_q: s.bounded_q,
        obs_norm: s.obs_norm,
    };
    let report_every = crate::bounds::train::REPORT_EVERY
        .check(s.report_every.unwrap_or(100))
        .map_err(|e| e.within("settings"))?;
    Ok((overrides, report_every))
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
    let pace = Pace::of([j]);
    pb::Job {
        id: j.id,
        name: j.name.clone(),
        worker: j.worker.clone().unwrap_or_default(),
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
        held: j.held,
        best_tested: j.best_tested.as_ref().map(evaluation_to_pb),
        best_step: j.best_step,
        updates_per_sec: pace.updates_per_sec,
        eta_s: pace.eta_s(),
        stopped_early_at: j.stopped_early_at,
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
        critic_grad_norm: m.critic_grad_norm,
        actor_grad_norm: m.actor_grad_norm,
        q_expert: m.q_expert,
        q_agent: m.q_agent,
        reward_expert: m.reward_expert,
        reward_agent: m.reward_agent,
        log_std: m.log_std,
        bc_term: m.bc_term,
        penalty_term: m.penalty_term,
        policy_chi2_term: m.policy_chi2_term,
    }
}

pub fn event_to_pb(e: &EventRow) -> Result<pb::JobEvent> {
    use pb::job_event::Body;
    let body = match e.body.clone() {
        Event::Started { worker, attempt, resumed_from_step, precision, overlap, threads } => {
            Body::Started(pb::JobStarted {
                attempt,
                resumed_from_step,
                precision: precision.map(|p| p.name().to_owned()).unwrap_or_default(),
                overlap,
                threads,
                worker: worker.unwrap_or_default(),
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
        Event::StoppedEarly { step, best_step, patience } => {
            Body::StoppedEarly(pb::JobStoppedEarly { step, best_step, patience })
        }
        Event::Held { step } => Body::Held(pb::JobHeld { step }),
        Event::Released => Body::Released(pb::JobReleased {}),
        Event::Unreadable { reason } => Body::Unreadable(pb::JobEventUnreadable { reason }),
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
