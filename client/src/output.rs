//! What the client prints: messages as JSON (for --json) and as tables.
use ciql_proto::v1 as pb;
use comfy_table::{Table, presets::NOTHING};
use serde_json::{Value, json};

pub fn table(header: &[&str], rows: Vec<Vec<String>>) -> String {
    let mut t = Table::new();
    t.load_style(NOTHING);
    t.set_header(header.iter().map(|h| h.to_uppercase()).collect::<Vec<_>>());
    for r in rows {
        t.add_row(r);
    }
    t.to_string()
}

pub fn percent(x: f64) -> String {
    format!("{:.0}%", 100.0 * x)
}

/// A success rate with its 95% interval and episode count: `64% [50, 76] of 50`.
pub fn rate(x: f64, low: f64, high: f64, episodes: u32) -> String {
    format!("{:.0}% [{:.0}, {:.0}] of {episodes}", 100.0 * x, 100.0 * low, 100.0 * high)
}

/// An evaluation's grasp rate, as [`rate`].
pub fn grasp(e: &pb::Evaluation) -> String {
    rate(e.grasp_success_rate, e.grasp_ci95_low, e.grasp_ci95_high, e.episodes)
}

/// A job's best: its re-test with the interval and episodes (`64% [57, 70] of 200 @ 41000`)
/// once re-tested, else the best screening's grasp rate so far (`screened 80%`).
pub fn best(tested: Option<&pb::Evaluation>, step: Option<u64>, screened: Option<f64>) -> String {
    match (tested, step) {
        (Some(e), Some(step)) => format!("{} @ {step}", grasp(e)),
        _ => screened.map_or("-".to_owned(), |r| format!("screened {}", percent(r))),
    }
}

/// An evaluation's lift rate, as [`rate`].
pub fn lift(e: &pb::Evaluation) -> String {
    rate(e.lift_success_rate, e.lift_ci95_low, e.lift_ci95_high, e.episodes)
}

/// Seconds as a short duration: `45s`, `56m`, `1h 32m`, `3d 4h`.
pub fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    let m = (s + 30) / 60;
    if s < 60 {
        format!("{s}s")
    } else if m < 60 {
        format!("{m}m")
    } else if m < 24 * 60 {
        format!("{}h {}m", m / 60, m % 60)
    } else {
        let h = (s + 1800) / 3600;
        format!("{}d {}h", h / 24, h % 24)
    }
}

/// A job's updates run of its budget (`83000/250000`), and `, stopped early` where
/// patience ended them (at `step`).
pub fn steps(step: u64, updates: u64, stopped_early_at: Option<u64>) -> String {
    match stopped_early_at {
        Some(_) => format!("{step}/{updates}, stopped early"),
        None => format!("{step}/{updates}"),
    }
}

/// What a running job has left: its remaining updates' time at the attempt's mean rate
/// (`56m at 52/s`), `re-testing` once the updates are done; `-` for a job not running or
/// before its attempt's first progress event. Of a Job or a SweepJob: its `state`, `step`,
/// the update its training ends at (`stopped_early_at`, else `updates`), `updates_per_sec`
/// and `eta_s`.
pub fn time_left(
    state: i32,
    step: u64,
    updates: u64,
    rate: Option<f64>,
    eta: Option<f64>,
) -> String {
    if state != i32::from(pb::JobState::Running) {
        return "-".to_owned();
    }
    match (rate, eta) {
        _ if step >= updates => "re-testing".to_owned(),
        (Some(rate), Some(eta)) => format!("{} at {rate:.0}/s", duration(eta)),
        _ => "-".to_owned(),
    }
}

/// The line of a job whose updates stopped early: `stopped at update 83000: no better
/// screening in the 50000 updates since 33000 (patience 50000); re-testing`.
pub fn stopped_early(s: &pb::JobStoppedEarly) -> String {
    format!(
        "stopped at update {}: no better screening in the {} updates since {} (patience {}); re-testing",
        s.step,
        s.step.saturating_sub(s.best_step),
        s.best_step,
        s.patience
    )
}

/// A sweep's updates left and the time they take at its running jobs' combined rate:
/// `317000 updates left: 1h 46m at 50/s, the running jobs' rate (re-tests not counted)`, or
/// `... (no job runs yet)`; empty once none are left.
pub fn sweep_left(s: &pb::Sweep) -> String {
    if s.updates_left == 0 {
        return String::new();
    }
    match (s.updates_per_sec, s.eta_s) {
        (Some(rate), Some(eta)) => format!(
            "{} updates left: {} at {rate:.0}/s, the running jobs' rate (re-tests not counted)",
            s.updates_left,
            duration(eta)
        ),
        _ => format!("{} updates left (no job runs yet)", s.updates_left),
    }
}

pub fn format_name(f: i32) -> &'static str {
    match pb::DatasetFormat::try_from(f) {
        Ok(pb::DatasetFormat::Hdf5) => "hdf5",
        Ok(pb::DatasetFormat::Trajectories) => "trajectories",
        Ok(pb::DatasetFormat::Combination) => "combination",
        Ok(pb::DatasetFormat::Generated) => "generated",
        _ => "unspecified",
    }
}

pub fn state_name(s: i32) -> &'static str {
    match pb::JobState::try_from(s) {
        Ok(pb::JobState::Queued) => "queued",
        Ok(pb::JobState::Running) => "running",
        Ok(pb::JobState::Succeeded) => "succeeded",
        Ok(pb::JobState::Failed) => "failed",
        Ok(pb::JobState::Cancelled) => "cancelled",
        _ => "unspecified",
    }
}

/// A job's state for a table: a held job says so (queued, it waits for `ciql release`;
/// running, it stops at its next update).
pub fn state_label(state: i32, held: bool) -> &'static str {
    match (pb::JobState::try_from(state), held) {
        (Ok(pb::JobState::Queued), true) => "held",
        (Ok(pb::JobState::Running), true) => "holding",
        _ => state_name(state),
    }
}

pub fn state_from_name(s: &str) -> anyhow::Result<pb::JobState> {
    Ok(match s {
        "queued" => pb::JobState::Queued,
        "running" => pb::JobState::Running,
        "succeeded" => pb::JobState::Succeeded,
        "failed" => pb::JobState::Failed,
        "cancelled" => pb::JobState::Cancelled,
        other => anyhow::bail!(
            "--state {other:?}: expected queued, running, succeeded, failed or cancelled"
        ),
    })
}

pub fn histogram_json(h: Option<&pb::Histogram>) -> Value {
    h.map_or(Value::Null, |h| json!({ "edges": h.edges, "counts": h.counts }))
}

pub fn dataset_json(d: &pb::Dataset) -> Value {
    json!({
        "id": d.id, "name": d.name, "env": d.env, "format": format_name(d.format), "description": d.description,
        "trajectories": d.trajectories, "transitions": d.transitions, "min_length": d.min_length, "max_length": d.max_length,
        "mean_length": d.mean_length, "length_histogram": histogram_json(d.length_histogram.as_ref()), "labelled": d.labelled,
        "sha256": d.sha256, "created_at": d.created_at,
        "parts": d.parts.iter().map(|p| json!({ "dataset_id": p.dataset_id, "trajectories": p.trajectories })).collect::<Vec<_>>(),
        "observation_size": d.observation_size, "action_size": d.action_size,
    })
}

pub fn evaluation_json(e: Option<&pb::Evaluation>) -> Value {
    e.map_or(Value::Null, |e| {
        json!({
            "episodes": e.episodes, "grasp_success_rate": e.grasp_success_rate, "grasp_ci95": [e.grasp_ci95_low, e.grasp_ci95_high],
            "lift_success_rate": e.lift_success_rate, "lift_ci95": [e.lift_ci95_low, e.lift_ci95_high],
            "mean_episode_length": e.mean_episode_length, "mean_table_touches": e.mean_table_touches,
        })
    })
}

pub fn job_json(j: &pb::Job) -> Value {
    json!({
        "id": j.id, "name": j.name, "state": state_name(j.state), "algorithm": j.algorithm, "env": j.env,
        "dataset_ids": j.dataset_ids, "seed": j.seed, "device": j.device,
        "config": serde_json::from_str::<Value>(&j.config_json).unwrap_or(Value::Null),
        "step": j.step, "updates": j.updates, "attempts": j.attempts, "worker": j.worker, "last_evaluation": evaluation_json(j.last_evaluation.as_ref()),
        "best_grasp_success_rate": j.best_grasp_success_rate, "best_step": j.best_step, "best_tested": evaluation_json(j.best_tested.as_ref()), "message": j.message, "policy_id": j.policy_id, "last_seq": j.last_seq,
        "created_at": j.created_at, "started_at": j.started_at, "finished_at": j.finished_at, "cancel_requested": j.cancel_requested, "held": j.held,
        "updates_per_sec": j.updates_per_sec, "eta_s": j.eta_s,
        "stopped_early_at": j.stopped_early_at,
    })
}

pub fn event_json(e: &pb::JobEvent) -> Value {
    use pb::job_event::Body;
    let (kind, body) = match &e.body {
        Some(Body::Snapshot(j)) => ("snapshot", job_json(j)),
        Some(Body::Started(s)) => (
            "started",
            json!({ "attempt": s.attempt, "worker": s.worker, "resumed_from_step": s.resumed_from_step, "precision": s.precision, "overlap": s.overlap, "threads": s.threads }),
        ),
        Some(Body::Progress(p)) => {
            let l = p.losses.unwrap_or_default();
            let losses = json!({
                "critic_loss": l.critic_loss, "expert_term": l.expert_term, "value_term": l.value_term,
                "chi2_term": l.chi2_term, "noise_term": l.noise_term, "actor_loss": l.actor_loss,
                "alpha_ent": l.alpha_ent, "critic_grad_norm": l.critic_grad_norm,
                "actor_grad_norm": l.actor_grad_norm, "q_expert": l.q_expert, "q_agent": l.q_agent,
                "reward_expert": l.reward_expert, "reward_agent": l.reward_agent, "log_std": l.log_std,
                "bc_term": l.bc_term, "penalty_term": l.penalty_term,
                "policy_chi2_term": l.policy_chi2_term,
            });
            (
                "progress",
                json!({ "step": p.step, "updates": p.updates, "losses": losses, "updates_per_sec": p.updates_per_sec, "eta_s": p.eta_s }),
            )
        }
        Some(Body::Evaluated(v)) => (
            "evaluated",
            json!({ "step": v.step, "evaluation": evaluation_json(v.evaluation.as_ref()) }),
        ),
        Some(Body::Screened(v)) => (
            "screened",
            json!({ "step": v.step, "evaluation": evaluation_json(v.evaluation.as_ref()), "kept": v.kept }),
        ),
        Some(Body::Tested(t)) => (
            "tested",
            json!({ "step": t.step, "last": t.last, "evaluation": evaluation_json(t.evaluation.as_ref()), "seeds": t.seeds.iter().map(|s| evaluation_json(Some(s))).collect::<Vec<_>>() }),
        ),
        Some(Body::Checkpoint(c)) => ("checkpoint", json!({ "step": c.step, "kind": c.kind })),
        Some(Body::StoppedEarly(s)) => (
            "stopped_early",
            json!({ "step": s.step, "best_step": s.best_step, "patience": s.patience }),
        ),
        Some(Body::Held(h)) => ("held", json!({ "step": h.step })),
        Some(Body::Released(_)) => ("released", json!({})),
        Some(Body::Unreadable(u)) => ("unreadable", json!({ "reason": u.reason })),
        Some(Body::Finished(f)) => (
            "finished",
            json!({ "state": state_name(f.state), "message": f.message, "policy_id": f.policy_id }),
        ),
        None => ("unknown", Value::Null),
    };
    json!({ "job_id": e.job_id, "seq": e.seq, "at": e.at, "type": kind, "body": body })
}

pub fn policy_json(p: &pb::Policy) -> Value {
    json!({
        "id": p.id, "job_id": p.job_id, "name": p.name, "algorithm": p.algorithm, "env": p.env,
        "observation_size": p.observation_size, "action_size": p.action_size,
        "checkpoints": p.checkpoints.iter().map(|c| json!({ "kind": c.kind, "step": c.step, "grasp_success_rate": c.grasp_success_rate, "tested": evaluation_json(c.tested.as_ref()), "sha256": c.sha256, "bytes": c.bytes })).collect::<Vec<_>>(),
        "last_evaluation": evaluation_json(p.last_evaluation.as_ref()), "created_at": p.created_at,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_round_to_their_two_largest_units() {
        let cases = [
            (0.4, "0s"),
            (59.4, "59s"),
            (59.6, "1m"),
            (89.0, "1m"),
            (90.0, "2m"),
            (3569.0, "59m"),
            (3570.0, "1h 0m"),
            (5520.0, "1h 32m"),
            (86399.0, "1d 0h"),
            (86309.0, "23h 58m"),
            (86400.0, "1d 0h"),
            (3.0 * 86400.0 + 4.0 * 3600.0 + 1799.0, "3d 4h"),
            (-5.0, "0s"),
        ];
        for (seconds, shown) in cases {
            assert_eq!(duration(seconds), shown, "{seconds} s");
        }
    }

    #[test]
    fn a_running_job_shows_its_time_left_then_its_re_tests() {
        let running = i32::from(pb::JobState::Running);
        let left = |step, rate: Option<f64>| {
            time_left(running, step, 250_000, rate, rate.map(|r| (250_000 - step) as f64 / r))
        };
        assert_eq!(left(75_000, Some(52.0)), "56m at 52/s");
        assert_eq!(left(75_000, None), "-", "before its first progress event");
        assert_eq!(left(250_000, Some(52.0)), "re-testing");
        let queued = i32::from(pb::JobState::Queued);
        assert_eq!(time_left(queued, 0, 250_000, None, None), "-");
    }

    #[test]
    fn a_job_stopped_early_says_so_and_re_tests() {
        assert_eq!(steps(83_000, 250_000, None), "83000/250000");
        assert_eq!(steps(83_000, 250_000, Some(83_000)), "83000/250000, stopped early");
        let running = i32::from(pb::JobState::Running);
        // Its training ends where it stopped: what is left is the re-test.
        assert_eq!(time_left(running, 83_000, 83_000, None, None), "re-testing");
        let s = pb::JobStoppedEarly { step: 83_000, best_step: 33_000, patience: 50_000 };
        assert_eq!(
            stopped_early(&s),
            "stopped at update 83000: no better screening in the 50000 updates since 33000 \
             (patience 50000); re-testing"
        );
    }

    #[test]
    fn a_sweep_shows_its_updates_left_and_their_time_at_the_running_rate() {
        let sweep = |left, rate: Option<f64>| pb::Sweep {
            updates_left: left,
            updates_per_sec: rate,
            eta_s: rate.map(|r| left as f64 / r),
            ..Default::default()
        };
        assert_eq!(
            sweep_left(&sweep(317_000, Some(50.0))),
            "317000 updates left: 1h 46m at 50/s, the running jobs' rate (re-tests not counted)"
        );
        assert_eq!(sweep_left(&sweep(500, None)), "500 updates left (no job runs yet)");
        assert_eq!(sweep_left(&sweep(0, Some(50.0))), "");
    }
}
