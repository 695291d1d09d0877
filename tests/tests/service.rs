//! The gRPC service end to end against a real ciqld on port 0 with a temporary data folder:
//! datasets (HDF5 and structured uploads), confidence scoring, training jobs watched to the
//! end, actions, recovered rewards and evaluation; a server killed mid-job resumes with no
//! gap in its events; cut uploads store nothing; bad input gets its code and field.
use std::time::Duration;

use ciql_proto::v1 as pb;
use ciql_tests::grpc::{Clients, quick_settings, trajectory};
use ciql_tests::postgres::Db;
use ciql_tests::{Server, eventually, generate};
use pb::job_event::Body;
use tonic::Code;

fn obs(len: usize) -> Vec<f32> {
    (0..len).map(|i| (i as f32 * 0.37).sin() * 0.3).collect()
}

fn finished(events: &[pb::JobEvent]) -> &pb::JobFinished {
    match events.last().and_then(|e| e.body.as_ref()) {
        Some(Body::Finished(f)) => f,
        other => panic!("the stream did not end with Finished: {other:?}"),
    }
}

async fn upload_score_train_watch_act_reward_evaluate_with(db: &Db) {
    let dir = tempfile::tempdir().unwrap();
    let better = generate(&dir.path().join("demos"), "better", 2, 0);
    let worse = generate(&dir.path().join("demos"), "worse", 1, 7);
    let server = db.start(&dir.path().join("data"), &[]);
    let mut c = Clients::new(server.channel().await, None);

    // Upload: HDF5 files and structured trajectories.
    let b = c.upload_file("better-2", "iiwa-lift-v1", &better).await.unwrap();
    assert!(!b.existing);
    let b = b.dataset.unwrap();
    assert_eq!(
        (b.trajectories, b.env.as_str(), b.format()),
        (2, "iiwa-lift-v1", pb::DatasetFormat::Hdf5)
    );
    assert!(b.labelled);
    assert_eq!(b.length_histogram.as_ref().unwrap().counts.iter().sum::<u64>(), 2);
    let w = c.upload_file("worse-1", "iiwa-lift-v1", &worse).await.unwrap().dataset.unwrap();
    let s = c
        .upload_trajectories("live", "iiwa-lift-v1", vec![trajectory(30, 1), trajectory(45, 2)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    assert_eq!((s.trajectories, s.transitions, s.min_length, s.max_length), (2, 75, 30, 45));
    let again = c.upload_file("better-2-again", "iiwa-lift-v1", &better).await.unwrap();
    assert!(again.existing, "the same content twice is the same dataset");
    assert_eq!(again.dataset.unwrap().id, b.id);

    // Combine, list, get.
    let mix = c
        .datasets
        .combine(pb::CombineRequest {
            name: "bw".into(),
            dataset_ids: vec![b.id, w.id],
            total: 3,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(mix.format(), pb::DatasetFormat::Combination);
    assert_eq!(mix.parts.iter().map(|p| p.trajectories).collect::<Vec<_>>(), vec![2, 1]);
    assert_eq!(mix.transitions, b.transitions + w.transitions);
    let listed =
        c.datasets.list(pb::ListDatasetsRequest::default()).await.unwrap().into_inner().datasets;
    assert_eq!(
        listed.iter().map(|d| d.name.as_str()).collect::<Vec<_>>(),
        ["better-2", "worse-1", "live", "bw"]
    );
    let by_name = c
        .datasets
        .get(pb::GetDatasetRequest { id: 0, name: "worse-1".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(by_name.id, w.id);

    // Score: the summary first, then weights per trajectory.
    let mut scored = c
        .datasets
        .score(pb::ScoreRequest { dataset_id: mix.id, params: None, include_weights: true })
        .await
        .unwrap()
        .into_inner();
    let Some(pb::score_response::Item::Summary(summary)) =
        scored.message().await.unwrap().unwrap().item
    else {
        panic!("summary first")
    };
    assert_eq!(summary.transitions, mix.transitions);
    assert!(summary.alpha > 0.0 && summary.alpha < 1.5, "{summary:?}");
    let auc = summary.roc_auc.expect("labelled data have an AUC");
    assert!(auc > 0.6, "scripted noise is told apart: AUC {auc}");
    assert_eq!(summary.params.unwrap().theta_n_deg, Some(60.0));
    let mut weights = 0;
    while let Some(m) = scored.message().await.unwrap() {
        let Some(pb::score_response::Item::Weights(t)) = m.item else {
            panic!("weights after the summary")
        };
        weights += t.weights.len();
    }
    assert_eq!(weights as u64, mix.transitions);

    // A short CIQL-A job, watched to completion.
    let job = c
        .jobs
        .create(pb::CreateJobRequest {
            algorithm: "ciql-a".into(),
            dataset_ids: vec![mix.id],
            // The protocol at a tiny budget: screened every 100 updates, the best 2 kept, they
            // and the last re-tested on 2 test seeds x 2 episodes.
            settings: Some(pb::TrainSettings {
                screen_every: Some(100),
                screen_episodes: Some(2),
                screen_horizon: Some(30),
                keep_top: Some(2),
                test_seeds: Some(2),
                ..quick_settings(300)
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .remove(0);
    assert_eq!(job.updates, 300);
    let events = c.watch_to_end(job.id, 0).await;
    assert!(matches!(events[0].body, Some(Body::Snapshot(_))) && events[0].seq == 0);
    let seqs: Vec<i64> = events[1..].iter().map(|e| e.seq).collect();
    assert_eq!(seqs, (1..=seqs.len() as i64).collect::<Vec<_>>(), "events numbered with no gap");
    let steps: Vec<u64> = events
        .iter()
        .filter_map(|e| match &e.body {
            Some(Body::Progress(p)) => Some(p.step),
            _ => None,
        })
        .collect();
    assert_eq!(steps, [50, 100, 150, 200, 250, 300]);
    // The started event says how the updates run: `auto` resolved, the environment beside them.
    let Some(Body::Started(started)) = &events[1].body else {
        panic!("the first event after the snapshot is started: {:?}", events[1])
    };
    assert!(
        ["fp32", "bf16"].contains(&started.precision.as_str())
            && started.overlap
            && started.threads >= 1,
        "{started:?}"
    );
    for e in &events {
        if let Some(Body::Progress(p)) = &e.body {
            let l = p.losses.as_ref().unwrap();
            assert!(l.critic_loss.is_finite() && l.actor_loss.is_finite(), "{p:?}");
        }
    }
    // Screened at 100, 200 and 300, two of them kept; each kept one (the last among them or
    // not) and the last re-tested, then `best` written: the best re-test's checkpoint.
    let screened: Vec<(u64, bool)> = events
        .iter()
        .filter_map(|e| match &e.body {
            Some(Body::Screened(v)) => Some((v.step, v.kept)),
            _ => None,
        })
        .collect();
    assert_eq!(screened.iter().map(|s| s.0).collect::<Vec<_>>(), [100, 200, 300]);
    let tests: Vec<&pb::JobTested> = events
        .iter()
        .filter_map(|e| match &e.body {
            Some(Body::Tested(t)) => Some(t),
            _ => None,
        })
        .collect();
    assert!(
        (2..=3).contains(&tests.len())
            && tests.last().unwrap().last
            && tests.last().unwrap().step == 300,
        "{tests:?}"
    );
    for t in &tests {
        let e = t.evaluation.as_ref().unwrap();
        assert_eq!((e.episodes, t.seeds.len()), (4, 2), "{t:?}");
        assert!(
            e.grasp_ci95_low <= e.grasp_success_rate && e.grasp_success_rate <= e.grasp_ci95_high
        );
    }
    let rank = |t: &pb::JobTested| {
        let e = t.evaluation.as_ref().unwrap();
        (
            (e.grasp_success_rate * 4.0).round() as u32,
            (e.lift_success_rate * 4.0).round() as u32,
            std::cmp::Reverse(t.step),
        )
    };
    let winner = tests.iter().max_by_key(|t| rank(t)).unwrap();
    let best_event = events.iter().rev().find_map(|e| match &e.body {
        Some(Body::Checkpoint(k)) if k.kind == "best" => Some(k.step),
        _ => None,
    });
    assert_eq!(best_event, Some(winner.step));
    let end = finished(&events);
    assert_eq!(end.state(), pb::JobState::Succeeded, "{end:?}");
    let done = c.jobs.get(pb::GetJobRequest { id: job.id }).await.unwrap().into_inner();
    assert_eq!(
        (done.state(), done.step, done.policy_id, done.attempts),
        (pb::JobState::Succeeded, 300, end.policy_id, 1)
    );
    assert_eq!(done.last_seq, *seqs.last().unwrap());

    // The policy: listed with its checkpoints, acting deterministically in [-1, 1].
    let policies = c
        .policies
        .list(pb::ListPoliciesRequest { job_id: job.id, env: String::new() })
        .await
        .unwrap()
        .into_inner()
        .policies;
    assert_eq!(policies.len(), 1);
    let policy = &policies[0];
    assert_eq!(
        (policy.id, policy.algorithm.as_str(), policy.observation_size),
        (end.policy_id, "ciql-a", 50)
    );
    let kinds: Vec<&str> = policy.checkpoints.iter().map(|k| k.kind.as_str()).collect();
    assert_eq!(kinds, ["best", "last"]);
    // The run was saved when training ended; now that the job has ended, nothing resumes it
    // and the save goes. The checkpoints stay.
    let job_dir = server.data_dir.join("jobs").join(job.id.to_string());
    let saved =
        events.iter().any(|e| matches!(&e.body, Some(Body::Checkpoint(k)) if k.kind == "resume"));
    assert!(saved, "the run was saved when training ended");
    eventually("the ended job's run save removed", || !job_dir.join("resume").exists()).await;
    assert!(job_dir.join("best").is_dir() && job_dir.join("last").is_dir());
    // The policy serves the best re-tested checkpoint and says so; the job too.
    let best = &policy.checkpoints[0];
    assert_eq!((best.step, best.tested.as_ref()), (winner.step, winner.evaluation.as_ref()));
    assert_eq!(best.grasp_success_rate, winner.evaluation.as_ref().map(|e| e.grasp_success_rate));
    assert_eq!(policy.checkpoints[1].tested.as_ref(), tests.last().unwrap().evaluation.as_ref());
    assert_eq!(
        (done.best_step, done.best_tested.as_ref()),
        (Some(winner.step), winner.evaluation.as_ref())
    );
    let act = |sample| pb::ActRequest {
        policy_id: policy.id,
        checkpoint: String::new(),
        observations: obs(150),
        sample,
    };
    let a1 = c.policies.act(act(false)).await.unwrap().into_inner();
    let a2 = c.policies.act(act(false)).await.unwrap().into_inner();
    assert_eq!((a1.batch, a1.actions.len()), (3, 21));
    assert_eq!(a1.actions, a2.actions, "the mean action is deterministic");
    assert!(a1.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
    let sampled = c.policies.act(act(true)).await.unwrap().into_inner();
    assert_ne!(sampled.actions, a1.actions);

    // Rewards: per transition, and per trajectory with the alignment report.
    let t = pb::Transitions {
        observations: obs(100),
        actions: vec![0.1; 14],
        next_observations: obs(100),
    };
    let r = c
        .policies
        .recover_reward(pb::RecoverRewardRequest {
            policy_id: policy.id,
            checkpoint: "last".into(),
            input: Some(pb::recover_reward_request::Input::Transitions(t)),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.rewards.len(), 2);
    assert!(r.rewards.iter().all(|x| x.is_finite()));
    let r = c
        .policies
        .recover_reward(pb::RecoverRewardRequest {
            policy_id: policy.id,
            checkpoint: String::new(),
            input: Some(pb::recover_reward_request::Input::DatasetId(mix.id)),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.trajectories.len(), 3);
    assert!(r.pearson_return_length.is_some_and(|p| (-1.0..=1.0).contains(&p)));

    // Evaluation in the simulation.
    let e = c
        .policies
        .evaluate(pb::EvaluateRequest {
            policy_id: policy.id,
            checkpoint: String::new(),
            episodes: 2,
            seed: Some(5),
            horizon: 30,
        })
        .await
        .unwrap()
        .into_inner();
    let ev = e.evaluation.unwrap();
    assert_eq!(ev.episodes, 2);
    assert!((0.0..=1.0).contains(&ev.grasp_success_rate));
    assert!(ev.mean_episode_length > 0.0 && ev.mean_episode_length <= 30.0);

    // A closed loop on one stream: one action per observation, in order.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::ControlRequest {
        item: Some(pb::control_request::Item::Open(pb::ControlOpen {
            policy_id: policy.id,
            checkpoint: String::new(),
            sample: false,
            rate_hz: 0.0,
        })),
    })
    .await
    .unwrap();
    let mut replies = c
        .policies
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    for tick in 0..5u64 {
        tx.send(pb::ControlRequest {
            item: Some(pb::control_request::Item::Observation(pb::ControlObservation {
                tick,
                values: obs(50),
            })),
        })
        .await
        .unwrap();
        let reply = replies.message().await.unwrap().unwrap();
        assert_eq!(reply.tick, tick);
        // Batches of other sizes round differently in float32: equal to 1e-5, not bit for bit.
        assert!(
            reply.action.iter().zip(&a1.actions[..7]).all(|(x, y)| (x - y).abs() < 1e-5),
            "{:?} vs {:?}",
            reply.action,
            &a1.actions[..7]
        );
    }
    drop(tx);
    assert!(replies.message().await.unwrap().is_none());

    // With patience the updates end early: 10-step screenings never grasp, so every one ties
    // the first (update 10) and 30 updates of patience stop the job at 40 of its 1000; it
    // re-tests and serves a policy as at the end of its budget.
    let patient = c
        .jobs
        .create(pb::CreateJobRequest {
            algorithm: "iq-learn".into(),
            dataset_ids: vec![mix.id],
            settings: Some(pb::TrainSettings {
                screen_every: Some(10),
                screen_episodes: Some(1),
                screen_horizon: Some(10),
                keep_top: Some(1),
                patience: Some(30),
                ..quick_settings(1000)
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .remove(0);
    let events = c.watch_to_end(patient.id, 0).await;
    let stopped: Vec<&pb::JobStoppedEarly> = events
        .iter()
        .filter_map(|e| match &e.body {
            Some(Body::StoppedEarly(s)) => Some(s),
            _ => None,
        })
        .collect();
    assert_eq!(stopped, [&pb::JobStoppedEarly { step: 40, best_step: 10, patience: 30 }]);
    let last_test = events.iter().rev().find_map(|e| match &e.body {
        Some(Body::Tested(t)) if t.last => Some(t.step),
        _ => None,
    });
    assert_eq!(last_test, Some(40));
    assert_eq!(finished(&events).state(), pb::JobState::Succeeded);
    let done = c.jobs.get(pb::GetJobRequest { id: patient.id }).await.unwrap().into_inner();
    assert_eq!((done.step, done.updates, done.stopped_early_at), (40, 1000, Some(40)));
    assert!(done.policy_id > 0);

    // Datasets used by no running job can be deleted; shared trajectories stay for the mix.
    let removed =
        c.datasets.delete(pb::DeleteDatasetRequest { id: w.id }).await.unwrap().into_inner();
    assert_eq!(removed.trajectories_removed, 0, "the mix still holds worse-1's trajectory");
    assert_eq!(
        c.datasets
            .get(pb::GetDatasetRequest { id: mix.id, name: String::new() })
            .await
            .unwrap()
            .into_inner()
            .trajectories,
        3
    );
    let removed =
        c.datasets.delete(pb::DeleteDatasetRequest { id: s.id }).await.unwrap().into_inner();
    assert_eq!(removed.trajectories_removed, 2);
}

#[tokio::test]
async fn upload_score_train_watch_act_reward_evaluate() {
    upload_score_train_watch_act_reward_evaluate_with(&Db::sqlite()).await
}

#[tokio::test]
async fn upload_score_train_watch_act_reward_evaluate_on_postgres() {
    upload_score_train_watch_act_reward_evaluate_with(&Db::postgres()).await
}

async fn a_server_killed_during_a_job_resumes_it_and_the_events_have_no_gap_with(db: &Db) {
    let dir = tempfile::tempdir().unwrap();
    let mut server = db.start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let d = c.dataset("synthetic", (0..4).map(|i| trajectory(60, i)).collect()).await;
    let settings = pb::TrainSettings {
        checkpoint_every: Some(300),
        report_every: Some(100),
        ..quick_settings(2000)
    };
    let job = c.job(d.id, settings).await;

    // Follow the job until its whole run is saved once, then kill the server outright.
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id: job.id, after_seq: 0 }).await.unwrap().into_inner();
    let mut seen = Vec::new();
    loop {
        let event =
            stream.message().await.unwrap().expect("the job ended before its run was saved");
        let saved = matches!(&event.body, Some(Body::Checkpoint(k)) if k.kind == "resume");
        seen.push(event);
        if saved {
            break;
        }
    }
    server.signal(libc::SIGKILL);
    server.wait_exit(Duration::from_secs(10));
    let last_seen = seen.last().unwrap().seq;
    let saved_at = match &seen.last().unwrap().body {
        Some(Body::Checkpoint(k)) => k.step,
        _ => unreachable!(),
    };

    // Restarted on the same data folder, the job resumes from its saved run and finishes;
    // watching from the last sequence number seen continues the stream with no gap.
    let server = db.start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let rest = c.watch_to_end(job.id, last_seen).await;
    let seqs: Vec<i64> = rest[1..].iter().map(|e| e.seq).collect();
    assert_eq!(seqs[0], last_seen + 1, "no gap after the last event seen");
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
    let restart = rest.iter().find_map(|e| match &e.body {
        Some(Body::Started(s)) if s.attempt == 2 => Some(s.clone()),
        _ => None,
    });
    let restart = restart.expect("a second start");
    assert!(restart.resumed_from_step >= saved_at, "{restart:?} after a save at {saved_at}");
    assert_eq!(finished(&rest).state(), pb::JobState::Succeeded);
    let done = c.jobs.get(pb::GetJobRequest { id: job.id }).await.unwrap().into_inner();
    assert_eq!((done.state(), done.step, done.attempts), (pb::JobState::Succeeded, 2000, 2));
    // Every event from the first is still there, numbered 1, 2, 3, ...
    let all = c.watch_to_end(job.id, 0).await;
    let all: Vec<i64> = all[1..].iter().map(|e| e.seq).collect();
    assert_eq!(all, (1..=all.len() as i64).collect::<Vec<_>>());
}

#[tokio::test]
async fn a_server_killed_during_a_job_resumes_it_and_the_events_have_no_gap() {
    a_server_killed_during_a_job_resumes_it_and_the_events_have_no_gap_with(&Db::sqlite()).await
}

#[tokio::test]
async fn a_server_killed_during_a_job_resumes_it_and_the_events_have_no_gap_on_postgres() {
    a_server_killed_during_a_job_resumes_it_and_the_events_have_no_gap_with(&Db::postgres()).await
}

/// A server that trains one job at a time, and a small synthetic dataset on it.
async fn one_job_at_a_time_with_a_dataset(
    db: &Db,
    dir: &std::path::Path,
) -> (Server, Clients, pb::Dataset) {
    let server = db.start(dir, &["--max-concurrent-jobs", "1"]);
    let mut c = Clients::new(server.channel().await, None);
    let d = c
        .upload_trajectories(
            "synthetic",
            "iiwa-lift-v1",
            vec![trajectory(40, 0), trajectory(50, 1)],
        )
        .await
        .unwrap()
        .dataset
        .unwrap();
    (server, c, d)
}

async fn cancelling_a_queued_job_ends_it_at_once_and_a_running_one_at_its_next_update_with(
    db: &Db,
) {
    let dir = tempfile::tempdir().unwrap();
    let (_server, mut c, d) = one_job_at_a_time_with_a_dataset(db, dir.path()).await;
    let create = pb::CreateJobRequest {
        algorithm: "iq-learn".into(),
        dataset_ids: vec![d.id],
        settings: Some(quick_settings(1_000_000)),
        seeds: vec![0, 1],
        ..Default::default()
    };
    let jobs = c.jobs.create(create).await.unwrap().into_inner().jobs;
    assert_eq!(
        jobs.iter().map(|j| j.name.as_str()).collect::<Vec<_>>(),
        ["iq-learn-s0", "iq-learn-s1"]
    );
    let (running, queued) = (jobs[0].id, jobs[1].id);
    // Wait for the first to run.
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id: running, after_seq: 0 }).await.unwrap().into_inner();
    while !matches!(stream.message().await.unwrap().unwrap().body, Some(Body::Progress(_))) {}
    assert_eq!(
        c.jobs.get(pb::GetJobRequest { id: queued }).await.unwrap().into_inner().state(),
        pb::JobState::Queued
    );
    // A dataset in use by an unfinished job cannot be deleted.
    let refused = c.datasets.delete(pb::DeleteDatasetRequest { id: d.id }).await.unwrap_err();
    assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");

    let q = c.jobs.cancel(pb::CancelJobRequest { id: queued }).await.unwrap().into_inner();
    assert_eq!(q.state(), pb::JobState::Cancelled);
    let r = c.jobs.cancel(pb::CancelJobRequest { id: running }).await.unwrap().into_inner();
    assert!(r.cancel_requested);
    let rest = c.watch_to_end(running, 0).await;
    let end = finished(&rest);
    assert_eq!(end.state(), pb::JobState::Cancelled);
    assert!(end.policy_id > 0, "a cancelled job keeps its last checkpoint as a policy");
    assert!(
        rest.iter().any(|e| matches!(&e.body, Some(Body::Checkpoint(k)) if k.kind == "resume"))
    );
    let again = c.jobs.cancel(pb::CancelJobRequest { id: running }).await.unwrap_err();
    assert_eq!(again.code(), Code::FailedPrecondition);
    let cancelled = c
        .jobs
        .list(pb::ListJobsRequest {
            states: vec![pb::JobState::Cancelled.into()],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(cancelled.len(), 2);
    assert!(
        c.jobs
            .list(pb::ListJobsRequest {
                states: vec![pb::JobState::Running.into()],
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner()
            .jobs
            .is_empty()
    );
}

#[tokio::test]
async fn cancelling_a_queued_job_ends_it_at_once_and_a_running_one_at_its_next_update() {
    cancelling_a_queued_job_ends_it_at_once_and_a_running_one_at_its_next_update_with(&Db::sqlite())
        .await
}

#[tokio::test]
async fn cancelling_a_queued_job_ends_it_at_once_and_a_running_one_at_its_next_update_on_postgres()
{
    cancelling_a_queued_job_ends_it_at_once_and_a_running_one_at_its_next_update_with(
        &Db::postgres(),
    )
    .await
}

async fn a_held_job_waits_with_its_run_saved_and_resumes_there_once_released_with(db: &Db) {
    let dir = tempfile::tempdir().unwrap();
    let (_server, mut c, d) = one_job_at_a_time_with_a_dataset(db, dir.path()).await;
    let create = |updates| pb::CreateJobRequest {
        algorithm: "ciql-a".into(),
        dataset_ids: vec![d.id],
        settings: Some(quick_settings(updates)),
        ..Default::default()
    };
    let first = c.jobs.create(create(3000)).await.unwrap().into_inner().jobs.remove(0);
    let second = c.jobs.create(create(300)).await.unwrap().into_inner().jobs.remove(0);
    let mut stream = c
        .jobs
        .watch(pb::WatchJobRequest { id: first.id, after_seq: 0 })
        .await
        .unwrap()
        .into_inner();
    while !matches!(stream.message().await.unwrap().unwrap().body, Some(Body::Progress(_))) {}
    // Running, it reports its rate and the time its remaining updates take; queued, neither.
    let get = |id| pb::GetJobRequest { id };
    let running = c.jobs.get(get(first.id)).await.unwrap().into_inner();
    let rate = running.updates_per_sec.expect("a running job's rate");
    let eta = running.eta_s.expect("a running job's time left");
    assert!(rate > 0.0 && running.step > 0, "{running:?}");
    let expected = (running.updates - running.step) as f64 / rate;
    assert!((eta - expected).abs() <= 1e-9 * expected.max(1.0), "{eta} s, not {expected}");
    let waiting = c.jobs.get(get(second.id)).await.unwrap().into_inner();
    assert_eq!((waiting.updates_per_sec, waiting.eta_s), (None, None), "{waiting:?}");

    // Queued: on hold at once. Running: at its next update, its whole run saved.
    let q = c.jobs.hold(pb::HoldJobRequest { id: second.id }).await.unwrap().into_inner();
    assert_eq!((q.state(), q.held), (pb::JobState::Queued, true));
    let r = c.jobs.hold(pb::HoldJobRequest { id: first.id }).await.unwrap().into_inner();
    assert!(r.held, "{r:?}");
    let mut seen = Vec::new();
    let held_at = loop {
        let event = stream.message().await.unwrap().expect("the job ended instead of holding");
        if let Some(Body::Held(h)) = &event.body {
            break h.step;
        }
        seen.push(event);
    };
    assert!(held_at > 0 && held_at < 3000, "held at {held_at}");
    assert!(
        seen.iter().any(
            |e| matches!(&e.body, Some(Body::Checkpoint(k)) if k.kind == "resume" && k.step == held_at)
        ),
        "the run is saved at the update it holds at: {seen:?}"
    );
    // Held, neither job starts: the one worker stays free.
    let waited = std::time::Instant::now();
    while c.jobs.get(get(first.id)).await.unwrap().into_inner().state() != pb::JobState::Queued {
        assert!(waited.elapsed() < Duration::from_secs(30), "the held job never left running");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    for id in [first.id, second.id] {
        let j = c.jobs.get(get(id)).await.unwrap().into_inner();
        assert_eq!((j.state(), j.held), (pb::JobState::Queued, true), "job {id}");
        assert_eq!((j.updates_per_sec, j.eta_s), (None, None), "job {id} is not running");
    }
    // Holding a held job again changes nothing.
    let before = c.jobs.get(get(first.id)).await.unwrap().into_inner();
    let again = c.jobs.hold(pb::HoldJobRequest { id: first.id }).await.unwrap().into_inner();
    assert_eq!(again, before);

    // Released, each resumes where it was held, and ends.
    for id in [second.id, first.id] {
        let j = c.jobs.release(pb::ReleaseJobRequest { id }).await.unwrap().into_inner();
        assert!(!j.held, "{j:?}");
    }
    let rest = c.watch_to_end(first.id, 0).await;
    let kinds: Vec<&str> = rest
        .iter()
        .filter_map(|e| match &e.body {
            Some(Body::Held(_)) => Some("held"),
            Some(Body::Released(_)) => Some("released"),
            Some(Body::Started(_)) => Some("started"),
            Some(Body::Finished(_)) => Some("finished"),
            _ => None,
        })
        .collect();
    assert_eq!(kinds, ["started", "held", "released", "started", "finished"]);
    let resumed = rest.iter().find_map(|e| match &e.body {
        Some(Body::Started(s)) if s.attempt == 2 => Some(s.resumed_from_step),
        _ => None,
    });
    assert_eq!(resumed, Some(held_at), "it resumes from the update it was held at");
    assert_eq!(finished(&rest).state(), pb::JobState::Succeeded);
    let other = c.watch_to_end(second.id, 0).await;
    assert!(matches!(&other[1].body, Some(Body::Held(h)) if h.step == 0), "{:?}", other[1]);
    assert_eq!(finished(&other).state(), pb::JobState::Succeeded);
    let done = c.jobs.get(get(first.id)).await.unwrap().into_inner();
    assert_eq!((done.step, done.held), (3000, false));

    // Only a job on hold is released; a finished job is not held.
    for result in [
        c.jobs.release(pb::ReleaseJobRequest { id: first.id }).await,
        c.jobs.hold(pb::HoldJobRequest { id: first.id }).await,
    ] {
        let e = result.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(e.message().contains(&format!("job {}", first.id)), "{e:?}");
    }
    let missing = c.jobs.hold(pb::HoldJobRequest { id: 999 }).await.unwrap_err();
    assert_eq!(missing.code(), Code::NotFound, "{missing:?}");
}

#[tokio::test]
async fn a_held_job_waits_with_its_run_saved_and_resumes_there_once_released() {
    a_held_job_waits_with_its_run_saved_and_resumes_there_once_released_with(&Db::sqlite()).await
}

#[tokio::test]
async fn a_held_job_waits_with_its_run_saved_and_resumes_there_once_released_on_postgres() {
    a_held_job_waits_with_its_run_saved_and_resumes_there_once_released_with(&Db::postgres()).await
}

async fn hold_open_upload(
    c: &mut Clients,
    name: &str,
) -> tokio::sync::mpsc::Sender<pb::UploadRequest> {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(ciql_tests::grpc::header(name, "iiwa-lift-v1", pb::DatasetFormat::Hdf5)).await.unwrap();
    tx.send(pb::UploadRequest { item: Some(pb::upload_request::Item::Chunk(vec![7u8; 100_000])) })
        .await
        .unwrap();
    let mut datasets = c.datasets.clone();
    tokio::spawn(
        async move { datasets.upload(tokio_stream::wrappers::ReceiverStream::new(rx)).await },
    );
    tx
}

fn spooled_files(data_dir: &std::path::Path) -> usize {
    std::fs::read_dir(data_dir.join("tmp")).map_or(0, |d| d.count())
}

#[tokio::test]
async fn an_upload_cut_midway_or_by_a_killed_server_stores_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);

    // The client goes away mid-stream.
    let tx = hold_open_upload(&mut c, "cut").await;
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while spooled_files(dir.path()) == 0 {
        assert!(std::time::Instant::now() < deadline, "the server never spooled the upload");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    drop(c);
    drop(tx);
    // Dropping the sender ends the stream cleanly with junk bytes: rejected, nothing kept.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while spooled_files(dir.path()) > 0 {
        assert!(std::time::Instant::now() < deadline, "the spool of a refused upload stayed");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut c = Clients::new(server.channel().await, None);
    assert!(
        c.datasets
            .list(pb::ListDatasetsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .datasets
            .is_empty()
    );

    // The server is killed mid-upload.
    let _tx = hold_open_upload(&mut c, "killed").await;
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while spooled_files(dir.path()) == 0 {
        assert!(std::time::Instant::now() < deadline, "the server never spooled the upload");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.signal(libc::SIGKILL);
    server.wait_exit(Duration::from_secs(10));
    let server = Server::start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    assert!(
        c.datasets
            .list(pb::ListDatasetsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .datasets
            .is_empty()
    );
    assert_eq!(spooled_files(dir.path()), 0, "a restart clears spools of a killed server");
}

fn expect(result: Result<impl std::fmt::Debug, tonic::Status>, code: Code, field: &str) {
    let status = result.expect_err("the call should fail");
    assert_eq!(status.code(), code, "{status:?}");
    assert!(
        status.message().starts_with(field) || status.message().contains(field),
        "{field:?} not named in {:?}",
        status.message()
    );
}

async fn bad_input_gets_its_status_code_and_names_its_field_and_loses_nothing_with(db: &Db) {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    generate(&demos, "better", 1, 3);
    let server = db.start(
        &dir.path().join("data"),
        &["--max-trajectory-length", "200", "--max-upload-bytes", "2000000"],
    );
    let mut c = Clients::new(server.channel().await, None);
    let good = c
        .upload_trajectories("good", "iiwa-lift-v1", vec![trajectory(20, 0)])
        .await
        .unwrap()
        .dataset
        .unwrap();

    // Uploads.
    expect(
        c.upload_trajectories("x", "iiwa-fly-v9", vec![trajectory(5, 0)]).await,
        Code::InvalidArgument,
        "header.env",
    );
    expect(
        c.upload_trajectories("bad name!", "iiwa-lift-v1", vec![trajectory(5, 0)]).await,
        Code::InvalidArgument,
        "header.name",
    );
    let mut ragged = trajectory(5, 1);
    ragged.observations.truncate(5 * 50);
    expect(
        c.upload_trajectories("x", "iiwa-lift-v1", vec![trajectory(5, 0), ragged]).await,
        Code::InvalidArgument,
        "trajectories[1].observations",
    );
    let mut nan = trajectory(5, 1);
    nan.observations[61] = f64::NAN;
    expect(
        c.upload_trajectories("x", "iiwa-lift-v1", vec![nan]).await,
        Code::InvalidArgument,
        "trajectories[0].observations[61]",
    );
    let mut wide = trajectory(5, 1);
    wide.observations.push(0.0);
    expect(
        c.upload_trajectories("x", "iiwa-lift-v1", vec![wide]).await,
        Code::InvalidArgument,
        "trajectories[0].observations",
    );
    let empty = pb::Trajectory { observations: vec![0.0; 50], ..Default::default() };
    expect(
        c.upload_trajectories("x", "iiwa-lift-v1", vec![empty]).await,
        Code::InvalidArgument,
        "trajectories[0].actions",
    );
    expect(
        c.upload_trajectories("x", "iiwa-lift-v1", vec![]).await,
        Code::InvalidArgument,
        "trajectories",
    );
    expect(
        c.upload_trajectories("x", "iiwa-lift-v1", vec![trajectory(201, 0)]).await,
        Code::ResourceExhausted,
        "trajectories[0].actions",
    );
    let junk = dir.path().join("junk.hdf5");
    std::fs::write(&junk, b"not an hdf5 file at all").unwrap();
    expect(c.upload_file("x", "iiwa-lift-v1", &junk).await, Code::InvalidArgument, "chunk");
    expect(
        c.upload_file("x", "iiwa-lift-v1", &demos.join("better_1.sim.hdf5")).await,
        Code::FailedPrecondition,
        "dataset and env disagree",
    );
    let big = dir.path().join("big.hdf5");
    std::fs::write(&big, vec![0u8; 2_100_000]).unwrap();
    expect(
        c.upload_file("x", "iiwa-lift-v1", &big).await,
        Code::ResourceExhausted,
        "upload over the limit",
    );
    let other = c.upload_trajectories("good", "iiwa-lift-v1", vec![trajectory(21, 0)]).await;
    expect(other, Code::AlreadyExists, "dataset name \"good\"");
    let no_header = c
        .datasets
        .upload(tokio_stream::iter(vec![pb::UploadRequest {
            item: Some(pb::upload_request::Item::Chunk(vec![1, 2])),
        }]))
        .await;
    expect(no_header, Code::InvalidArgument, "header");

    // Scoring.
    let theta = |t: f64| pb::ScoreRequest {
        dataset_id: good.id,
        params: Some(pb::ConfidenceParams { theta_n_deg: Some(t), ..Default::default() }),
        include_weights: false,
    };
    expect(c.datasets.score(theta(0.0)).await, Code::InvalidArgument, "params.theta_n_deg");
    expect(c.datasets.score(theta(180.5)).await, Code::InvalidArgument, "params.theta_n_deg");
    assert!(c.datasets.score(theta(180.0)).await.is_ok());
    let both = pb::ScoreRequest {
        dataset_id: good.id,
        params: Some(pb::ConfidenceParams {
            mu: Some(5.0),
            epsilon: Some(0.9),
            ..Default::default()
        }),
        include_weights: false,
    };
    expect(c.datasets.score(both).await, Code::InvalidArgument, "params.epsilon");
    expect(
        c.datasets.score(pb::ScoreRequest { dataset_id: 999, ..Default::default() }).await,
        Code::NotFound,
        "dataset 999",
    );

    // Jobs.
    let job = |algorithm: &str, env: &str, datasets: Vec<i64>| pb::CreateJobRequest {
        algorithm: algorithm.into(),
        env: env.into(),
        dataset_ids: datasets,
        settings: Some(quick_settings(10)),
        ..Default::default()
    };
    expect(c.jobs.create(job("gail", "", vec![good.id])).await, Code::InvalidArgument, "algorithm");
    expect(c.jobs.create(job("ciql-a", "", vec![])).await, Code::InvalidArgument, "dataset_ids");
    expect(c.jobs.create(job("ciql-a", "", vec![999])).await, Code::NotFound, "dataset 999");
    expect(
        c.jobs.create(job("ciql-a", "iiwa-fly-v9", vec![good.id])).await,
        Code::InvalidArgument,
        "env",
    );
    expect(
        c.jobs.create(job("ciql-a", "iiwa-stack-v1", vec![good.id])).await,
        Code::FailedPrecondition,
        "dataset and env disagree",
    );
    let bad_lr = pb::CreateJobRequest {
        settings: Some(pb::TrainSettings { critic_lr: Some(-1.0), ..quick_settings(10) }),
        ..job("ciql-a", "", vec![good.id])
    };
    expect(c.jobs.create(bad_lr).await, Code::InvalidArgument, "settings.critic_lr");
    let bad_decay = pb::CreateJobRequest {
        settings: Some(pb::TrainSettings { lr_end_factor: Some(1.5), ..quick_settings(10) }),
        ..job("ciql-a", "", vec![good.id])
    };
    expect(c.jobs.create(bad_decay).await, Code::InvalidArgument, "settings.lr_end_factor");
    let long_decay = pb::CreateJobRequest {
        settings: Some(pb::TrainSettings {
            lr_decay_updates: Some(u64::MAX),
            ..quick_settings(10)
        }),
        ..job("ciql-a", "", vec![good.id])
    };
    expect(c.jobs.create(long_decay).await, Code::InvalidArgument, "settings.lr_decay_updates");
    let zero = pb::CreateJobRequest {
        settings: Some(pb::TrainSettings { updates: Some(0), ..quick_settings(10) }),
        ..job("ciql-a", "", vec![good.id])
    };
    expect(c.jobs.create(zero).await, Code::InvalidArgument, "settings.updates");
    let preset = pb::CreateJobRequest {
        settings: Some(pb::TrainSettings { preset: "fastest".into(), ..quick_settings(10) }),
        ..job("ciql-a", "", vec![good.id])
    };
    expect(c.jobs.create(preset).await, Code::InvalidArgument, "settings.preset");
    let precision = pb::CreateJobRequest {
        settings: Some(pb::TrainSettings { precision: "fp16".into(), ..quick_settings(10) }),
        ..job("ciql-a", "", vec![good.id])
    };
    expect(c.jobs.create(precision).await, Code::InvalidArgument, "settings.precision");
    let theta = pb::CreateJobRequest {
        confidence: Some(pb::ConfidenceParams { theta_n_deg: Some(-3.0), ..Default::default() }),
        ..job("ciql-a", "", vec![good.id])
    };
    expect(c.jobs.create(theta).await, Code::InvalidArgument, "confidence.theta_n_deg");
    expect(c.jobs.get(pb::GetJobRequest { id: 42 }).await, Code::NotFound, "job 42");

    // Policies.
    expect(
        c.policies
            .act(pb::ActRequest { policy_id: 7, observations: obs(50), ..Default::default() })
            .await,
        Code::NotFound,
        "policy 7",
    );
    let trained =
        c.jobs.create(job("ciql-a", "", vec![good.id])).await.unwrap().into_inner().jobs.remove(0);
    let end = c.watch_to_end(trained.id, 0).await;
    let policy = finished(&end).policy_id;
    let act =
        |o: Vec<f32>| pb::ActRequest { policy_id: policy, observations: o, ..Default::default() };
    expect(c.policies.act(act(obs(49))).await, Code::InvalidArgument, "observations");
    expect(c.policies.act(act(vec![])).await, Code::InvalidArgument, "observations");
    let mut o = obs(100);
    o[53] = f32::INFINITY;
    expect(c.policies.act(act(o)).await, Code::InvalidArgument, "observations[53]");
    expect(
        c.policies.act(pb::ActRequest { checkpoint: "middle".into(), ..act(obs(50)) }).await,
        Code::InvalidArgument,
        "checkpoint",
    );
    let t = pb::Transitions {
        observations: obs(100),
        actions: vec![0.0; 7],
        next_observations: obs(100),
    };
    let r = pb::RecoverRewardRequest {
        policy_id: policy,
        checkpoint: String::new(),
        input: Some(pb::recover_reward_request::Input::Transitions(t)),
    };
    expect(c.policies.recover_reward(r).await, Code::InvalidArgument, "transitions.actions");

    // Nothing stored was lost along the way.
    let datasets =
        c.datasets.list(pb::ListDatasetsRequest::default()).await.unwrap().into_inner().datasets;
    assert_eq!(datasets.len(), 1);
    assert_eq!(datasets[0], good);
}

#[tokio::test]
async fn bad_input_gets_its_status_code_and_names_its_field_and_loses_nothing() {
    bad_input_gets_its_status_code_and_names_its_field_and_loses_nothing_with(&Db::sqlite()).await
}

#[tokio::test]
async fn bad_input_gets_its_status_code_and_names_its_field_and_loses_nothing_on_postgres() {
    bad_input_gets_its_status_code_and_names_its_field_and_loses_nothing_with(&Db::postgres()).await
}

async fn sigterm_saves_a_running_job_which_resumes_at_the_next_start_even_with_a_watch_open_with(
    db: &Db,
) {
    let dir = tempfile::tempdir().unwrap();
    let mut server = db.start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let d = c
        .upload_trajectories(
            "synthetic",
            "iiwa-lift-v1",
            vec![trajectory(40, 0), trajectory(50, 1)],
        )
        .await
        .unwrap()
        .dataset
        .unwrap();
    let job = c
        .jobs
        .create(pb::CreateJobRequest {
            algorithm: "ciql-a".into(),
            dataset_ids: vec![d.id],
            settings: Some(quick_settings(1_000_000)),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .remove(0);
    // A watcher that stays connected.
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id: job.id, after_seq: 0 }).await.unwrap().into_inner();
    while !matches!(stream.message().await.unwrap().unwrap().body, Some(Body::Progress(_))) {}
    server.signal(libc::SIGTERM);
    let status = server.wait_exit(Duration::from_secs(30));
    assert!(status.success(), "{status:?}");
    drop(stream);

    let server = db.start(dir.path(), &[]);
    let mut c = Clients::new(server.channel().await, None);
    let mut stream =
        c.jobs.watch(pb::WatchJobRequest { id: job.id, after_seq: 0 }).await.unwrap().into_inner();
    let resumed = loop {
        match stream.message().await.unwrap().expect("the job ended").body {
            Some(Body::Started(s)) if s.attempt == 2 => break s,
            _ => {}
        }
    };
    assert!(resumed.resumed_from_step > 0, "the stop saved the run: {resumed:?}");
    c.jobs.cancel(pb::CancelJobRequest { id: job.id }).await.unwrap();
}

#[tokio::test]
async fn sigterm_saves_a_running_job_which_resumes_at_the_next_start_even_with_a_watch_open() {
    sigterm_saves_a_running_job_which_resumes_at_the_next_start_even_with_a_watch_open_with(
        &Db::sqlite(),
    )
    .await
}

#[tokio::test]
async fn sigterm_saves_a_running_job_which_resumes_at_the_next_start_even_with_a_watch_open_on_postgres()
 {
    sigterm_saves_a_running_job_which_resumes_at_the_next_start_even_with_a_watch_open_with(
        &Db::postgres(),
    )
    .await
}

/// The statements ciqld logged (target `sqlx::query`) in `log` from byte `from` to `to`,
/// each as the first words sqlx summarises it by (its `summary` field).
fn statements(log: &std::path::Path, from: usize, to: usize) -> Vec<String> {
    let text = std::fs::read(log).unwrap();
    let window =
        String::from_utf8_lossy(&text[from.min(text.len())..to.min(text.len())]).into_owned();
    window
        .lines()
        .filter(|l| l.contains("sqlx::query"))
        .map(|l| {
            let summary = l.split("summary=\"").nth(1).unwrap_or(l);
            summary.split('"').next().unwrap_or(summary).to_owned()
        })
        .collect()
}

/// A ciqld logging its statements (`sqlx::query=debug`) to a file in `dir`, running one job
/// at a time, with a small dataset uploaded.
async fn logged_server_with_a_dataset(
    dir: &std::path::Path,
) -> (Server, std::path::PathBuf, Clients, pb::Dataset) {
    let log = dir.join("ciqld.log");
    let server = Server::start_logging(
        &dir.join("data"),
        &["--max-concurrent-jobs", "1"],
        "warn,sqlx::query=debug",
        &log,
    );
    let mut c = Clients::new(server.channel().await, None);
    let d = c
        .upload_trajectories("synthetic", "iiwa-lift-v1", vec![trajectory(40, 0)])
        .await
        .unwrap()
        .dataset
        .unwrap();
    (server, log, c, d)
}

/// Checks that the statements logged between `from` and `to` are about 20 events' own
/// writes (their insert and the job's step) and nothing else, with `watchers` following.
fn only_the_events_own_writes(log: &std::path::Path, from: usize, to: usize, watchers: &str) {
    let window = statements(log, from, to);
    let inserts = window.iter().filter(|s| s.contains("INSERT INTO job_events")).count();
    assert!(inserts >= 15, "about 20 events were stored in the window: {inserts}\n{window:#?}");
    let other: Vec<&String> = window
        .iter()
        .filter(|s| {
            !(s.contains("INSERT INTO job_events")
                // The event's fenced update of its job (one statement: the change and the
                // lease check).
                || s.starts_with("UPDATE jobs SET step")
                // The worker's lease renewal: one per heartbeat, whatever the events and
                // the watchers.
                || s.starts_with("UPDATE jobs SET lease_expires_at")
                || s.starts_with("BEGIN")
                || s.starts_with("COMMIT"))
        })
        .collect();
    assert!(
        other.is_empty(),
        "with {watchers}, {inserts} events cost these statements beyond their own writes: {other:#?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_hundred_watchers_of_a_job_cost_the_database_nothing_per_event() {
    const WATCHERS: usize = 200;
    let dir = tempfile::tempdir().unwrap();
    let (server, log, mut c, d) = logged_server_with_a_dataset(dir.path()).await;
    let settings = pb::TrainSettings { report_every: Some(10), ..quick_settings(1_000_000) };
    let create = pb::CreateJobRequest {
        algorithm: "iq-learn".into(),
        dataset_ids: vec![d.id],
        settings: Some(settings),
        ..Default::default()
    };
    let job = c.jobs.create(create).await.unwrap().into_inner().jobs[0].id;

    // 200 streams over 4 connections, each reading until it has seen `until`.
    let (seen_tx, mut seen_rx) = tokio::sync::mpsc::unbounded_channel::<(usize, i64)>();
    let (until_tx, until_rx) = tokio::sync::watch::channel(i64::MAX);
    let mut channels = Vec::new();
    for _ in 0..4 {
        channels.push(server.channel().await);
    }
    let mut watchers = Vec::new();
    for w in 0..WATCHERS {
        let mut client = pb::jobs_client::JobsClient::new(channels[w % 4].clone());
        let (seen, until) = (seen_tx.clone(), until_rx.clone());
        watchers.push(tokio::spawn(async move {
            let mut stream = client
                .watch(pb::WatchJobRequest { id: job, after_seq: 0 })
                .await
                .unwrap()
                .into_inner();
            let mut last = 0;
            while let Some(e) = stream.message().await.unwrap() {
                if e.seq == 0 {
                    continue;
                }
                assert_eq!(e.seq, last + 1, "watcher {w}: events in order, none missed");
                last = e.seq;
                let _ = seen.send((w, last));
                if last >= *until.borrow() {
                    break;
                }
            }
            last
        }));
    }
    // Every watcher live: each has seen an event stored after all of them subscribed.
    let mut newest = vec![0i64; WATCHERS];
    let wait_all = |newest: &Vec<i64>, at: i64| newest.iter().all(|&s| s >= at);
    let start = loop {
        let (w, s) = tokio::time::timeout(Duration::from_secs(120), seen_rx.recv())
            .await
            .expect("events keep coming")
            .unwrap();
        newest[w] = s;
        if wait_all(&newest, 1) {
            break *newest.iter().max().unwrap() + 1;
        }
    };
    while !wait_all(&newest, start) {
        let (w, s) = seen_rx.recv().await.unwrap();
        newest[w] = s;
    }
    let from = std::fs::metadata(&log).unwrap().len() as usize;
    // Twenty more events, each delivered to all 200.
    let end = start + 20;
    until_tx.send(end).unwrap();
    while !wait_all(&newest, end) {
        let (w, s) = tokio::time::timeout(Duration::from_secs(120), seen_rx.recv())
            .await
            .expect("events keep coming")
            .unwrap();
        newest[w] = s;
    }
    let to = std::fs::metadata(&log).unwrap().len() as usize;
    for w in watchers {
        assert!(w.await.unwrap() >= end);
    }
    c.jobs.cancel(pb::CancelJobRequest { id: job }).await.unwrap();

    only_the_events_own_writes(&log, from, to, &format!("{WATCHERS} watchers"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sweep_watchers_follow_progress_without_reading_the_database() {
    const WATCHERS: usize = 20;
    let dir = tempfile::tempdir().unwrap();
    let (server, log, _, d) = logged_server_with_a_dataset(dir.path()).await;
    let settings = pb::TrainSettings { report_every: Some(10), ..quick_settings(1_000_000) };
    let mut sweeps = pb::sweeps_client::SweepsClient::new(server.channel().await);
    // Two jobs: one trains, one waits in the queue.
    let sweep = sweeps
        .create(pb::CreateSweepRequest {
            name: "watched".into(),
            algorithms: vec!["iq-learn".into()],
            dataset_ids: vec![d.id],
            seeds: vec![0, 1],
            settings: Some(settings),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .id;

    // Each watcher reports the newest step it saw; the stream must end with every job over.
    let (seen_tx, mut seen_rx) = tokio::sync::mpsc::unbounded_channel::<(usize, u64)>();
    let mut watchers = Vec::new();
    for w in 0..WATCHERS {
        let mut client = pb::sweeps_client::SweepsClient::new(server.channel().await);
        let seen = seen_tx.clone();
        watchers.push(tokio::spawn(async move {
            let mut stream =
                client.watch(pb::GetSweepRequest { id: sweep }).await.unwrap().into_inner();
            let (mut newest, mut last) = (0, None);
            while let Some(s) = stream.message().await.unwrap() {
                let step = s.jobs.iter().map(|j| j.step).sum::<u64>();
                assert!(step >= newest, "watcher {w}: steps never go back ({newest} then {step})");
                newest = step;
                let _ = seen.send((w, step));
                last = Some(s);
            }
            last.expect("at least one snapshot")
        }));
    }
    let mut newest = vec![0u64; WATCHERS];
    let mut wait_all = async |at: u64, newest: &mut Vec<u64>| {
        while !newest.iter().all(|&s| s >= at) {
            let (w, s) = tokio::time::timeout(Duration::from_secs(120), seen_rx.recv())
                .await
                .expect("snapshots keep coming")
                .unwrap();
            newest[w] = s;
        }
    };
    wait_all(1, &mut newest).await;
    let start = *newest.iter().max().unwrap() + 10;
    wait_all(start, &mut newest).await;
    let from = std::fs::metadata(&log).unwrap().len() as usize;
    // Twenty progress events, each seen by all 20 watchers.
    wait_all(start + 200, &mut newest).await;
    let to = std::fs::metadata(&log).unwrap().len() as usize;
    sweeps.cancel(pb::GetSweepRequest { id: sweep }).await.unwrap();
    for w in watchers {
        let last = tokio::time::timeout(Duration::from_secs(60), w)
            .await
            .expect("the watch ends once the sweep is over")
            .unwrap();
        assert!(last.finished && last.cancelled == 2, "{last:?}");
    }

    only_the_events_own_writes(&log, from, to, &format!("{WATCHERS} sweep watchers"));
}
