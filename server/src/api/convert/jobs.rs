//! Jobs: creating and listing them, their settings, states and events.
use ciql_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::jobs::pace::Pace;
use crate::jobs::plan::JobRequest;
use crate::jobs::{Event, JobState};
use crate::learn::learner::{FilterForm, Init, UpdateMetrics};
use crate::learn::objectives::{Algorithm, Chi2Weighting};
use crate::learn::overrides::Overrides;
use crate::learn::precision::PrecisionSetting;
use crate::learn::train::{Evaluation, WarmupPolicy};
use crate::store::{EventRow, JobRow};

use super::*;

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
