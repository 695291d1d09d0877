//! The store on both databases: the SQLite and PostgreSQL schemas agree, and every kind of
//! statement the store runs gives the same answers on a real PostgreSQL server as on a
//! SQLite file.
use std::collections::BTreeSet;

use ciql_tests::postgres::Postgres;

use super::*;
use crate::demos::Trajectory;
use crate::jobs::{Event, JobState};
use crate::learn::evaluate::Evaluation;
use crate::learn::objectives::Algorithm;
use crate::learn::train::TrainConfig;

/// A W3C traceparent stored with a job.
const TRACE_PARENT: &str = "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01";

/// (table, column, NOT NULL) of every table but sqlx's own.
async fn sqlite_columns(store: &Store) -> BTreeSet<(String, String, bool)> {
    let Pool::Sqlite(p) = &store.pool else { unreachable!() };
    let rows: Vec<(String, String, bool)> = sqlx::query_as(
        "SELECT m.name, c.name, c.\"notnull\" OR c.pk > 0 FROM sqlite_master m JOIN pragma_table_info(m.name) c
         WHERE m.type = 'table' AND m.name NOT LIKE 'sqlite_%' AND m.name <> '_sqlx_migrations'",
    )
    .fetch_all(p)
    .await
    .unwrap();
    rows.into_iter().collect()
}

async fn postgres_columns(store: &Store) -> BTreeSet<(String, String, bool)> {
    let Pool::Postgres(p) = &store.pool else { unreachable!() };
    let rows: Vec<(String, String, bool)> = sqlx::query_as(
        "SELECT table_name::TEXT, column_name::TEXT, is_nullable = 'NO' FROM information_schema.columns
         WHERE table_schema = 'public' AND table_name <> '_sqlx_migrations'",
    )
    .fetch_all(p)
    .await
    .unwrap();
    rows.into_iter().collect()
}

#[tokio::test]
async fn sqlite_and_postgres_schemas_agree_on_tables_columns_and_nulls() {
    let pg = Postgres::start();
    let dir = tempfile::tempdir().unwrap();
    let sqlite = Store::open(dir.path()).await.unwrap();
    let postgres = Store::connect(&Database::parse(&pg.database()).unwrap()).await.unwrap();
    assert_eq!(postgres.kind(), "postgres");
    let (s, p) = (sqlite_columns(&sqlite).await, postgres_columns(&postgres).await);
    assert!(s.len() > 60, "{s:?}");
    let only = |a: &BTreeSet<_>, b: &BTreeSet<_>| a.difference(b).cloned().collect::<Vec<_>>();
    assert!(s == p, "only in SQLite: {:?}\nonly in PostgreSQL: {:?}", only(&s, &p), only(&p, &s));
    // Opening again applies nothing twice.
    let again = Store::connect(&Database::parse(&pg.database()).unwrap()).await.unwrap();
    let newest = PG_MIGRATOR.iter().map(|m| m.version).max().unwrap();
    assert_eq!(again.schema_version().await.unwrap(), newest);
}

fn trajectory(name: &str, t: usize, shift: f64) -> Trajectory {
    let n = 3;
    let obs = (0..(t + 1) * n).map(|i| i as f64 * 0.25 + shift).collect();
    let actions = (0..t).map(|i| [i as f64 * 0.1 - shift; 7]).collect();
    Trajectory::new(name.into(), obs, n, actions)
        .unwrap()
        .with_rewards((0..t).map(|i| i as f64).collect())
        .with_labels(Some((0..t).map(|i| i % 2 == 0).collect()))
}

fn dataset(name: &str, demos: Vec<Trajectory>) -> NewDataset {
    NewDataset {
        name: name.into(),
        env: "iiwa-lift-v1".into(),
        format: Format::Trajectories,
        description: "d".into(),
        source: serde_json::json!({ "file_env": "Lift", "n": [1, 2.5e-7] }),
        observation_size: 3,
        action_size: 7,
        demos,
    }
}

fn evaluation(rate: f64) -> Evaluation {
    Evaluation {
        episodes: 10,
        grasp_success_rate: rate,
        lift_success_rate: rate / 2.0,
        mean_episode_length: 123.5,
        mean_table_touches: 0.3,
    }
}

/// Everything a scenario read back, with the clocks' times left out.
#[derive(Debug, PartialEq)]
struct Seen {
    datasets: Vec<(DatasetInfo, bool)>,
    demos: Vec<Vec<f64>>,
    jobs: Vec<JobRow>,
    events: Vec<(i64, i64, Event)>,
    policies: Vec<PolicyRow>,
    sweep: (String, serde_json::Value, Vec<(SweepCell, i64, JobState)>),
    requeued: Vec<(i64, JobState)>,
    cancels: Vec<String>,
    holds: Vec<String>,
    removed: u32,
    filtered: Vec<Vec<i64>>,
}

fn untimed(mut info: DatasetInfo) -> DatasetInfo {
    info.created_at.clear();
    info
}

fn untimed_job(mut j: JobRow) -> JobRow {
    j.created_at.clear();
    j.started_at = j.started_at.map(|_| "set".into());
    j.finished_at = j.finished_at.map(|_| "set".into());
    j
}

async fn scenario(store: &Store) -> Seen {
    let a = dataset("a", vec![trajectory("demo_1", 4, 0.0), trajectory("demo_2", 2, 1.0)]);
    let (first, existed) = store.insert_dataset(a).await.unwrap();
    let again =
        dataset("a-again", vec![trajectory("demo_1", 4, 0.0), trajectory("demo_2", 2, 1.0)]);
    let (same, existed_again) = store.insert_dataset(again).await.unwrap();
    assert!(!existed && existed_again && same.id == first.id);
    let taken = store.insert_dataset(dataset("a", vec![trajectory("x", 3, 9.0)])).await;
    assert!(matches!(taken, Err(Error::AlreadyExists(_))), "{taken:?}");
    let (b, _) =
        store.insert_dataset(dataset("b", vec![trajectory("demo_9", 5, 2.0)])).await.unwrap();
    let (c, _) = store
        .insert_combination("a+b", "iiwa-lift-v1", "mix", &[(first.id, vec![1]), (b.id, vec![0])])
        .await
        .unwrap();
    store
        .insert_confidence_run(c.id, &serde_json::json!({"mu": 10}), &serde_json::json!({}))
        .await
        .unwrap();
    let demos = store.dataset_demos(c.id).await.unwrap();
    let page = store.dataset_demos_page(first.id, 1, 1).await.unwrap();
    assert_eq!(page.len(), 1);
    assert_eq!(page[0].name, "demo_2");

    let config = TrainConfig::preset("default", Algorithm::CiqlA).unwrap();
    let job = |name: &str, datasets: Vec<i64>| NewJob {
        name: name.into(),
        algorithm: "ciql-a".into(),
        env: "iiwa-lift-v1".into(),
        seed: 7,
        device: "cpu".into(),
        config: config.clone(),
        report_every: 100,
        updates: 1000,
        dataset_ids: datasets,
        trace_parent: Some(TRACE_PARENT.into()),
    };
    let ids = store
        .insert_jobs(&[job("j1", vec![c.id, first.id]), job("j2", vec![b.id])], 10)
        .await
        .unwrap();
    let over = store.insert_jobs(&vec![job("j3", vec![b.id]); 9], 10).await;
    assert!(matches!(over, Err(Error::ResourceExhausted(_))), "{over:?}");
    let start = store.record_start("test", 1).await.unwrap();
    let claimed = store.claim_next_job(start, "w1", 30.0).await.unwrap().unwrap();
    let lease = Lease::of(&claimed, "w1");
    assert_eq!(claimed.worker.as_deref(), Some("w1"));
    assert_eq!(claimed.id, ids[0]);
    assert_eq!(claimed.trace_parent.as_deref(), Some(TRACE_PARENT), "kept for the worker");
    let started = Event::Started {
        worker: Some("w1".into()),
        attempt: 1,
        resumed_from_step: 0,
        precision: None,
        overlap: true,
        threads: 1,
    };
    store.append_job_event(&lease, &started, &JobChange::default()).await.unwrap();
    let screened = Event::Screened { step: 500, evaluation: evaluation(0.3), kept: true };
    let change = JobChange {
        step: Some(500),
        last_evaluation: Some(evaluation(0.3)),
        best_success: Some(0.3),
        best_step: Some(500),
        best_tested: Some(evaluation(0.25)),
        updates_per_sec: Some(12.5),
        stopped_early_at: None,
    };
    store.append_job_event(&lease, &screened, &change).await.unwrap();
    assert_eq!(store.job(ids[0]).await.unwrap().updates_per_sec, Some(12.5));
    store.update_job(&lease, &JobChange { step: Some(600), ..Default::default() }).await.unwrap();
    let stopped = Event::StoppedEarly { step: 600, best_step: 500, patience: 100 };
    let change = JobChange { stopped_early_at: Some(600), ..Default::default() };
    store.append_job_event(&lease, &stopped, &change).await.unwrap();
    let row = store.job(ids[0]).await.unwrap();
    assert_eq!((row.stopped_early_at, row.last_update(), row.step), (Some(600), 600, 600));
    let policy = NewPolicy {
        name: "p".into(),
        algorithm: "ciql-a".into(),
        env: "iiwa-lift-v1".into(),
        observation_size: 3,
        action_size: 7,
        checkpoints: vec![CheckpointRow {
            kind: "best".into(),
            step: 500,
            success_rate: Some(0.25),
            path: "jobs/1/best".into(),
            sha256: "ab".into(),
            bytes: 4096,
            tested: Some(evaluation(0.25)),
        }],
    };
    let (policy_id, finished) = store
        .finish_job(
            &lease,
            JobState::Succeeded,
            "done",
            |policy_id| Event::Finished {
                state: JobState::Succeeded,
                message: "done".into(),
                policy_id,
            },
            Some(&policy),
        )
        .await
        .unwrap();
    assert_eq!(finished.seq, 4, "after started, screened and stopped_early");
    let bench_policy = store.insert_policy(&policy).await.unwrap();
    assert!(policy_id.is_some() && bench_policy > policy_id.unwrap());

    let cell = |algorithm: &str, seed| SweepCell {
        algorithm: algorithm.into(),
        dataset_id: b.id,
        theta_n_deg: 60.0,
        seed,
    };
    let sweep_id = store
        .insert_sweep(
            "s",
            &serde_json::json!({ "updates": 1000, "lr": 3e-5 }),
            &[
                (cell("ciql-a", 0), job("s1", vec![b.id])),
                (cell("iq-learn", 1), job("s2", vec![b.id])),
            ],
            10,
        )
        .await
        .unwrap();
    let sweep = store.sweep(sweep_id).await.unwrap();
    assert_eq!(store.sweeps().await.unwrap().len(), 1);
    let mut cancels = Vec::new();
    let (state, cancelled) =
        store.request_cancel(sweep.jobs[0].1.id, &Event::cancelled_while_queued()).await.unwrap();
    cancels.push(format!("{state:?} {}", cancelled.is_some()));
    // A queued job on hold is passed over until released; holding it again stores nothing.
    let mut holds = Vec::new();
    let (state, held) = store.request_hold(ids[1]).await.unwrap();
    holds.push(format!("{state:?} {:?}", held.map(|e| e.body)));
    let (state, held) = store.request_hold(ids[1]).await.unwrap();
    holds.push(format!("{state:?} {:?}", held.map(|e| e.body)));
    let running = store.claim_next_job(start, "w2", 30.0).await.unwrap().unwrap();
    assert_ne!(running.id, ids[1], "a held job is not claimed");
    assert!(store.job(ids[1]).await.unwrap().held);
    let (state, released) = store.release_job(ids[1]).await.unwrap();
    holds.push(format!("{state:?} {:?}", released.map(|e| e.body)));
    holds.push(format!("{:?}", store.release_job(ids[1]).await));
    holds.push(format!("{:?}", store.request_hold(ids[0]).await));
    let renewed = |id, cancel_requested, held| Renewed { id, cancel_requested, held };
    assert_eq!(
        store.renew_leases("w2", 30.0).await.unwrap(),
        vec![renewed(running.id, false, false)]
    );
    // A running job on hold: its worker learns it at the renewal; released before it
    // stopped, it runs on.
    let (state, held) = store.request_hold(running.id).await.unwrap();
    holds.push(format!("{state:?} {:?}", held.map(|e| e.body)));
    assert_eq!(
        store.renew_leases("w2", 30.0).await.unwrap(),
        vec![renewed(running.id, false, true)]
    );
    let (state, released) = store.release_job(running.id).await.unwrap();
    holds.push(format!("{state:?} {:?}", released.map(|e| e.body)));
    let (state, cancelled) =
        store.request_cancel(running.id, &Event::cancelled_while_queued()).await.unwrap();
    cancels.push(format!("{state:?} {}", cancelled.is_some()));
    let done = store.request_cancel(ids[0], &Event::cancelled_while_queued()).await;
    cancels.push(format!("{done:?}"));
    assert_eq!(
        store.renew_leases("w2", 30.0).await.unwrap(),
        vec![renewed(running.id, true, false)],
        "the cancel reaches the worker"
    );
    holds.push(format!("{:?}", store.request_hold(running.id).await));
    // A lease that ran out: its job is taken back; a job another worker holds is not.
    let stale = store.claim_next_job(start, "w3", 0.0).await.unwrap().unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    let stale_lease = Lease::of(&stale, "w3");
    let failed =
        |m: &str| Event::Finished { state: JobState::Failed, message: m.into(), policy_id: None };
    let expired = store
        .requeue_interrupted_jobs(Interrupted::Expired, &Event::cancelled_while_queued(), 3, failed)
        .await
        .unwrap();
    assert_eq!(expired, vec![(stale.id, JobState::Queued)]);
    let refused = store.append_job_event(&stale_lease, &started, &JobChange::default()).await;
    assert!(matches!(refused, Err(Error::LeaseLost(id)) if id == stale.id), "{refused:?}");
    let again = store.claim_next_job(start, "w4", 30.0).await.unwrap().unwrap();
    assert_eq!((again.id, again.attempts), (stale.id, stale.attempts + 1));
    let stale_finish = store
        .finish_job(
            &stale_lease,
            JobState::Succeeded,
            "",
            |_| Event::cancelled_while_queued(),
            None,
        )
        .await;
    assert!(
        matches!(stale_finish, Err(Error::LeaseLost(_))),
        "a taken-over job cannot be ended by its old worker"
    );
    let stale_requeue = store.requeue_job(&stale_lease, Some(&Event::Held { step: 7 })).await;
    assert!(
        matches!(&stale_requeue, Ok(v) if v.is_empty()),
        "nor sent back to the queue, nor given an event: {stale_requeue:?}"
    );
    assert_eq!(store.job(again.id).await.unwrap().state, JobState::Running);
    // A held job whose worker died goes back to the queue on hold.
    let (state, _) = store.request_hold(again.id).await.unwrap();
    holds.push(format!("{state:?}"));
    let mine = store
        .requeue_interrupted_jobs(
            Interrupted::OfWorker("w4"),
            &Event::cancelled_while_queued(),
            3,
            failed,
        )
        .await
        .unwrap();
    assert_eq!(mine, vec![(again.id, JobState::Queued)]);
    assert!(store.job(again.id).await.unwrap().held);
    assert!(store.claim_next_job(start, "w5", 30.0).await.unwrap().is_none(), "it stays on hold");
    let (state, released) = store.release_job(again.id).await.unwrap();
    holds.push(format!("{state:?} {:?}", released.map(|e| e.body)));
    // A restart of the one process on a file: the flagged running job ends cancelled, the
    // other (its third interruption, under 5) goes back to the queue.
    store.claim_next_job(start, "w1", 30.0).await.unwrap().unwrap();
    let requeued = store
        .requeue_interrupted_jobs(Interrupted::All, &Event::cancelled_while_queued(), 5, |m| {
            Event::Finished { state: JobState::Failed, message: m.into(), policy_id: None }
        })
        .await
        .unwrap();
    store.requeue_job(&Lease::of(&running, "w2"), None).await.unwrap();
    // Released while its worker was already stopping for the hold: back in the queue, not
    // held, its history saying both.
    while store.claim_next_job(start, "w6", 30.0).await.unwrap().is_some() {}
    let late = store.insert_jobs(&[job("j4", vec![b.id])], 10).await.unwrap()[0];
    let stopping = store.claim_next_job(start, "w7", 30.0).await.unwrap().unwrap();
    assert_eq!(stopping.id, late);
    store.request_hold(late).await.unwrap();
    store.release_job(late).await.unwrap();
    let back = store.requeue_job(&Lease::of(&stopping, "w7"), Some(&Event::Held { step: 9 })).await;
    let bodies: Vec<Event> = back.unwrap().into_iter().map(|e| e.body).collect();
    assert_eq!(bodies, [Event::Held { step: 9 }, Event::Released]);
    let row = store.job(late).await.unwrap();
    assert_eq!((row.state, row.held), (JobState::Queued, false));
    let in_use = store.delete_dataset(b.id).await;
    assert!(matches!(in_use, Err(Error::FailedPrecondition(_))), "{in_use:?}");
    let removed = store.delete_dataset(same.id).await.unwrap_or(u32::MAX);

    let all = store.jobs(&JobFilter::default()).await.unwrap();
    let mut events = Vec::new();
    for j in &all {
        for e in store.job_events(j.id, 0, 100).await.unwrap() {
            events.push((e.job_id, e.seq, e.body));
        }
    }
    let ids_of = |rows: Vec<JobRow>| rows.iter().map(|j| j.id).collect::<Vec<_>>();
    let filtered = vec![
        ids_of(
            store
                .jobs(&JobFilter { states: vec![JobState::Queued], ..Default::default() })
                .await
                .unwrap(),
        ),
        ids_of(
            store
                .jobs(&JobFilter {
                    states: vec![JobState::Succeeded, JobState::Cancelled],
                    algorithm: Some("ciql-a".into()),
                    dataset_id: Some(b.id),
                    limit: 5,
                })
                .await
                .unwrap(),
        ),
    ];
    let mut policies = store.policies(None, Some("iiwa-lift-v1"), None).await.unwrap();
    for p in &mut policies {
        p.created_at.clear();
    }
    let sweep = store.sweep(sweep_id).await.unwrap();
    Seen {
        datasets: store
            .datasets(None)
            .await
            .unwrap()
            .into_iter()
            .map(|d| (untimed(d), existed))
            .collect(),
        demos: demos.iter().map(|d| d.states().to_vec()).collect(),
        jobs: all.into_iter().map(untimed_job).collect(),
        events,
        policies,
        sweep: (
            sweep.name,
            sweep.spec,
            sweep.jobs.into_iter().map(|(c, j)| (c, j.id, j.state)).collect(),
        ),
        requeued,
        cancels,
        holds,
        removed,
        filtered,
    }
}

#[tokio::test]
async fn every_statement_answers_the_same_on_postgres_as_on_sqlite() {
    let pg = Postgres::start();
    let dir = tempfile::tempdir().unwrap();
    let sqlite = scenario(&Store::open(dir.path()).await.unwrap()).await;
    let store = Store::connect(&Database::parse(&pg.database()).unwrap()).await.unwrap();
    let postgres = scenario(&store).await;
    assert_eq!(sqlite.datasets.len(), 2, "{:?}", sqlite.datasets);
    assert_eq!(sqlite.jobs.len(), 5);
    assert!(sqlite.events.len() >= 5, "{:?}", sqlite.events);
    let h = &sqlite.holds;
    assert_eq!(h.len(), 10, "{h:?}");
    assert_eq!(
        [&h[0], &h[1], &h[2], &h[5], &h[6], &h[8], &h[9]],
        [
            "Queued Some(Held { step: 0 })",
            "Queued None",
            "Queued Some(Released)",
            "Running None",
            "Running None",
            "Running",
            "Queued Some(Released)"
        ],
        "{h:?}"
    );
    assert!(
        h[3].contains("FailedPrecondition") && h[3].contains("is not on hold (queued)"),
        "{h:?}"
    );
    assert!(h[4].contains("FailedPrecondition") && h[4].contains("has already succeeded"), "{h:?}");
    assert!(h[7].contains("FailedPrecondition") && h[7].contains("is being cancelled"), "{h:?}");
    assert_eq!(sqlite, postgres);
}

#[test]
fn database_urls_are_parsed_and_their_passwords_kept_out_of_messages() {
    assert_eq!(
        Database::parse("sqlite:///var/lib/ciql/ciql.db"),
        Ok(Database::Sqlite("/var/lib/ciql/ciql.db".into()))
    );
    assert_eq!(Database::parse("sqlite://data/x.db"), Ok(Database::Sqlite("data/x.db".into())));
    let pg = Database::parse("postgres://ciql:s3cret@db:5432/ciql").unwrap();
    assert_eq!(pg.describe(), "postgres://ciql:***@db:5432/ciql");
    assert!(Database::parse("postgresql://u@h/db").is_ok());
    let e = Database::parse("mysql://u:pw@h/db").unwrap_err();
    assert!(e.contains("neither sqlite://PATH nor postgres://") && !e.contains("pw"), "{e}");
    assert!(Database::parse("sqlite://").unwrap_err().contains("names no file"));
}
