//! A short CPU training run on iiwa-lift-v1 with scripted demonstrations: a few hundred
//! updates, finite losses, checkpoints that load back to identical actions.
use ciql_server::demos::scripted::{self, Quality};
use ciql_server::learn::checkpoint;
use ciql_server::learn::learner::LearnerConfig;
use ciql_server::learn::objectives::Algorithm;
use ciql_server::learn::train::{self, Compute, Progress, TrainConfig};
use ciql_server::sim::registry::CompiledEnv;
use ciql_server::sim::scene;

#[test]
fn a_few_hundred_updates_stay_finite_and_checkpoints_reload_to_identical_actions() {
    tch::set_num_threads(2);
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let mut demos: Vec<_> = scripted::generate_set(&compiled, Quality::Better, 2, 0)
        .unwrap()
        .0
        .into_iter()
        .map(|d| d.obs)
        .collect();
    demos.extend(
        scripted::generate_set(&compiled, Quality::Worse, 1, 0)
            .unwrap()
            .0
            .into_iter()
            .map(|d| d.obs),
    );
    let out = tempfile::tempdir().unwrap();
    for algorithm in [Algorithm::CiqlA, Algorithm::IqLearn] {
        let config = TrainConfig {
            learner: LearnerConfig {
                hidden: vec![64, 64],
                batch: 64,
                ..LearnerConfig::new(algorithm)
            },
            updates: 300,
            warmup_steps: 200,
            screen_every: 150,
            screen_episodes: 1,
            screen_horizon: 40,
            keep_top: 1,
            test_episodes: 1,
            test_seeds: 1,
            test_horizon: 40,
            ..TrainConfig::new(algorithm)
        };
        let dir = out.path().join(algorithm.name());
        let mut updates_seen = 0;
        let outcome = train::train(
            &compiled,
            &demos,
            &config,
            Compute { device: tch::Device::Cpu, threads: 1 },
            &dir,
            false,
            |p| {
                if let Progress::Update { metrics, .. } = p {
                    updates_seen += 1;
                    for v in [
                        metrics.critic_loss,
                        metrics.actor_loss,
                        metrics.expert_term,
                        metrics.value_term,
                        metrics.chi2_term,
                    ] {
                        assert!(v.is_finite(), "{algorithm:?}: {metrics:?}");
                    }
                }
                true
            },
        )
        .unwrap();
        assert_eq!((outcome.updates, updates_seen), (300, 300));
        assert_eq!(outcome.screenings.len(), 2);
        // One kept screened checkpoint (or none apart from the last, when 300 ranks first) and the last re-tested.
        assert!(
            !outcome.tests.is_empty()
                && outcome.tests.len() <= 2
                && outcome.tests.last().unwrap().last,
            "{:?}",
            outcome.tests
        );
        assert!(outcome.mean_confidence > 0.0 && outcome.mean_confidence < 1.5);

        // The last checkpoint loads, twice to the same actions (save-load identity is the
        // checkpoint module's own test).
        let (a, manifest) = checkpoint::load(&dir.join("last"), tch::Device::Cpu).unwrap();
        let (b, _) = checkpoint::load(&dir.join("last"), tch::Device::Cpu).unwrap();
        assert_eq!(manifest.updates, 300);
        assert_eq!(manifest.env.id, "iiwa-lift-v1");
        let obs: Vec<f32> = demos[0].states()[..50 * 4].iter().map(|&v| v as f32).collect();
        assert_eq!(a.act_mean(&obs), b.act_mean(&obs));
        assert!(dir.join("best/actor.safetensors").exists());

        // Rewards recovered along each demonstration, finite, one per transition.
        let report = ciql_server::learn::reward::alignment(&a, &demos);
        assert_eq!(report.trajectories.len(), demos.len());
        for (t, d) in report.trajectories.iter().zip(&demos) {
            assert_eq!(t.rewards.len(), d.len());
            assert!(t.rewards.iter().all(|r| r.is_finite()) && t.discounted_return.is_finite());
        }
        assert!(report.pearson_return_length.is_some_and(|r| (-1.0..=1.0).contains(&r)));
    }
}

#[test]
fn cancelling_stops_at_the_next_update() {
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let demos: Vec<_> = scripted::generate_set(&compiled, Quality::Better, 1, 3)
        .unwrap()
        .0
        .into_iter()
        .map(|d| d.obs)
        .collect();
    let config = TrainConfig {
        learner: LearnerConfig {
            hidden: vec![16],
            batch: 8,
            ..LearnerConfig::new(Algorithm::CiqlE)
        },
        updates: 1000,
        warmup_steps: 20,
        screen_episodes: 0,
        test_episodes: 0,
        ..TrainConfig::new(Algorithm::CiqlE)
    };
    let out = tempfile::tempdir().unwrap();
    let outcome = train::train(
        &compiled,
        &demos,
        &config,
        Compute { device: tch::Device::Cpu, threads: 1 },
        out.path(),
        false,
        |p| !matches!(p, Progress::Update { step: 25, .. }),
    )
    .unwrap();
    assert!(outcome.cancelled);
    assert_eq!(outcome.updates, 25);
}

#[test]
fn a_run_stopped_and_resumed_ends_bit_identical_to_one_run_straight() {
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let demos: Vec<_> = scripted::generate_set(&compiled, Quality::Worse, 1, 7)
        .unwrap()
        .0
        .into_iter()
        .map(|d| d.obs)
        .collect();
    let config = TrainConfig {
        learner: LearnerConfig {
            hidden: vec![32, 32],
            batch: 16,
            ..LearnerConfig::new(Algorithm::CiqlA)
        },
        updates: 60,
        warmup_steps: 30,
        screen_every: 20,
        screen_episodes: 1,
        screen_horizon: 10,
        keep_top: 2,
        test_episodes: 1,
        test_seeds: 2,
        test_horizon: 10,
        train_horizon: 25,
        checkpoint_every: 0,
        lr_end_factor: 0.5,
        ..TrainConfig::new(Algorithm::CiqlA)
    };
    let (straight, stopped) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let a = train::train(
        &compiled,
        &demos,
        &config,
        Compute { device: tch::Device::Cpu, threads: 1 },
        straight.path(),
        false,
        |_| true,
    )
    .unwrap();
    let cut = train::train(
        &compiled,
        &demos,
        &config,
        Compute { device: tch::Device::Cpu, threads: 1 },
        stopped.path(),
        false,
        |p| !matches!(p, Progress::Update { step: 33, .. }),
    )
    .unwrap();
    assert!(cut.cancelled && cut.updates == 33);
    let b = train::train(
        &compiled,
        &demos,
        &config,
        Compute { device: tch::Device::Cpu, threads: 1 },
        stopped.path(),
        true,
        |_| true,
    )
    .unwrap();
    // The same checkpoints, byte for byte, in other folders.
    let digests = |o: &train::TrainOutcome| {
        o.checkpoints.iter().map(|(kind, c)| (*kind, c.sha256.clone())).collect::<Vec<_>>()
    };
    let want = digests(&a);
    assert_eq!(digests(&b), want);
    assert_eq!(want.iter().map(|(k, _)| *k).collect::<Vec<_>>(), ["best", "last"]);
    let (mut a, mut b) = (a, b);
    (a.checkpoints, b.checkpoints) = (Vec::new(), Vec::new());
    assert_eq!(a, b);
    let (la, _) = checkpoint::load(&straight.path().join("last"), tch::Device::Cpu).unwrap();
    let (lb, _) = checkpoint::load(&stopped.path().join("last"), tch::Device::Cpu).unwrap();
    let obs: Vec<f32> = demos[0].states()[..50 * 5].iter().map(|&v| v as f32).collect();
    assert_eq!(la.act_mean(&obs), lb.act_mean(&obs));
    // Kept at 20, 40 and 60 at most two: 2 or 3 re-tests (the last among them), 2 seeds each.
    assert!(
        (2..=3).contains(&a.tests.len())
            && a.tests.iter().all(|t| t.seeds.len() == 2 && t.evaluation.episodes == 2),
        "{:?}",
        a.tests
    );

    // Stopped in the middle of its re-test (at the second checkpoint's), the run is saved at
    // its last update and resumed, it tests the rest: the same outcome and `best`.
    let retest = tempfile::tempdir().unwrap();
    let mut tested = 0;
    let cut = train::train(
        &compiled,
        &demos,
        &config,
        Compute { device: tch::Device::Cpu, threads: 1 },
        retest.path(),
        false,
        |p| {
            tested += usize::from(matches!(p, Progress::Tested(_)));
            !(tested == 1 && matches!(p, Progress::Testing))
        },
    )
    .unwrap();
    assert!(cut.cancelled && cut.updates == 60 && cut.tests.len() == 1, "{cut:?}");
    assert_eq!(train::saved_run_step(retest.path()), Some(60));
    let mut updates_after = 0;
    let c = train::train(
        &compiled,
        &demos,
        &config,
        Compute { device: tch::Device::Cpu, threads: 1 },
        retest.path(),
        true,
        |p| {
            updates_after += usize::from(matches!(p, Progress::Update { .. }));
            true
        },
    )
    .unwrap();
    assert_eq!(digests(&c), want);
    let c = train::TrainOutcome { checkpoints: Vec::new(), ..c };
    assert_eq!((&c, updates_after), (&a, 0));
    assert!(
        a.best_step.is_some()
            && a.best_step
                == a.tests
                    .iter()
                    .max_by_key(|t| (
                        t.evaluation.grasps(),
                        t.evaluation.lifts(),
                        std::cmp::Reverse(t.step)
                    ))
                    .map(|t| t.step)
    );
    let read =
        |dir: &std::path::Path| std::fs::read(dir.join("best").join("actor.safetensors")).unwrap();
    assert_eq!(read(straight.path()), read(retest.path()));
}
