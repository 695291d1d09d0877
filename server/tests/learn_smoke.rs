//! A short CPU training run on iiwa-lift-v1 with scripted demonstrations: a few hundred
//! updates, finite losses, checkpoints that load back to identical actions.
use ciql_server::demos::scripted::{self, Quality};
use ciql_server::learn::checkpoint;
use ciql_server::learn::learner::LearnerConfig;
use ciql_server::learn::objectives::Algorithm;
use ciql_server::learn::train::{self, Compute, Progress, TrainConfig};
use ciql_server::sim::registry::CompiledEnv;
use ciql_server::sim::scene;

/// `count` scripted demonstrations of `quality` from `seed`, as observation trajectories.
fn scripted_demos(
    compiled: &CompiledEnv,
    quality: Quality,
    count: usize,
    seed: u64,
) -> Vec<ciql_server::demos::Trajectory> {
    let set = scripted::generate_set(compiled, quality, count, seed).unwrap().0;
    set.into_iter().map(|d| d.obs).collect()
}

#[test]
fn a_few_hundred_updates_stay_finite_and_checkpoints_reload_to_identical_actions() {
    tch::set_num_threads(2);
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let mut demos = scripted_demos(&compiled, Quality::Better, 2, 0);
    demos.extend(scripted_demos(&compiled, Quality::Worse, 1, 0));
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
            train::Run {
                compiled: &compiled,
                demos: &demos,
                config: &config,
                compute: Compute { device: tch::Device::Cpu, threads: 1 },
                out: &dir,
                resume: false,
            },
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
    let demos = scripted_demos(&compiled, Quality::Better, 1, 3);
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
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: out.path(),
            resume: false,
        },
        |p| !matches!(p, Progress::Update { step: 25, .. }),
    )
    .unwrap();
    assert!(outcome.cancelled);
    assert_eq!(outcome.updates, 25);
}

#[test]
fn patience_ends_the_updates_and_a_run_resumed_after_it_only_re_tests() {
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let demos = scripted_demos(&compiled, Quality::Better, 1, 5);
    // Screenings of 10 steps never grasp or lift (the gripper starts far above the cube):
    // every one ties the first, at update 10, so 30 updates of patience end the run at 40.
    let config = TrainConfig {
        learner: LearnerConfig {
            hidden: vec![16],
            batch: 8,
            ..LearnerConfig::new(Algorithm::IqLearn)
        },
        updates: 1000,
        warmup_steps: 20,
        screen_every: 10,
        screen_episodes: 1,
        screen_horizon: 10,
        keep_top: 2,
        patience: 30,
        test_episodes: 1,
        test_seeds: 1,
        test_horizon: 10,
        checkpoint_every: 500,
        ..TrainConfig::new(Algorithm::IqLearn)
    };
    let out = tempfile::tempdir().unwrap();
    let mut seen = Vec::new();
    // Stopped at its first re-test: saved where the updates ended, with no test done.
    let cut = train::train(
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: out.path(),
            resume: false,
        },
        |p| {
            match p {
                Progress::Update { .. } | Progress::Testing => {}
                other => seen.push(other.clone()),
            }
            !matches!(p, Progress::Testing)
        },
    )
    .unwrap();
    assert!(cut.cancelled && cut.stopped_early && cut.updates == 40, "{cut:?}");
    assert_eq!(cut.screenings.iter().map(|s| s.0).collect::<Vec<_>>(), [10, 20, 30, 40]);
    let stop = seen.iter().position(|p| *p == Progress::StoppedEarly { step: 40, best_step: 10 });
    let screened_40 =
        seen.iter().position(|p| matches!(p, Progress::Screened { step: 40, .. })).unwrap();
    assert_eq!(stop, Some(screened_40 + 1), "after the screening that spent it: {seen:?}");
    assert_eq!(train::saved_run_step(out.path()), Some(40));
    // Resumed, it runs no update: it re-tests the kept checkpoints and the last, at 40.
    let mut updates_after = 0;
    let resumed = train::train(
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: out.path(),
            resume: true,
        },
        |p| {
            updates_after += usize::from(matches!(p, Progress::Update { .. }));
            true
        },
    )
    .unwrap();
    assert_eq!((updates_after, resumed.updates, resumed.cancelled), (0, 40, false));
    assert!(resumed.stopped_early);
    let tested: Vec<(usize, bool)> = resumed.tests.iter().map(|t| (t.step, t.last)).collect();
    // Ties keep the later: 30 and 40 kept, 30 re-tested, then the last.
    assert_eq!(tested, [(30, false), (40, true)]);
    assert!(resumed.best_step.is_some() && out.path().join("best").exists());
}

#[test]
fn a_run_stopped_and_resumed_ends_bit_identical_to_one_run_straight() {
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let demos = scripted_demos(&compiled, Quality::Worse, 1, 7);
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
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: straight.path(),
            resume: false,
        },
        |_| true,
    )
    .unwrap();
    let cut = train::train(
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: stopped.path(),
            resume: false,
        },
        |p| !matches!(p, Progress::Update { step: 33, .. }),
    )
    .unwrap();
    assert!(cut.cancelled && cut.updates == 33);
    let b = train::train(
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: stopped.path(),
            resume: true,
        },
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
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: retest.path(),
            resume: false,
        },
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
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute: Compute { device: tch::Device::Cpu, threads: 1 },
            out: retest.path(),
            resume: true,
        },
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

#[test]
fn ciqld_eval_writes_one_playable_video_per_episode_in_which_the_arm_moves() {
    use ciql_server::video::{caption::BAND_HEIGHT, mp4, render::Image};
    tch::set_num_threads(1);
    let compiled = CompiledEnv::build("iiwa-lift-v1", 0, &scene::assets_dir()).unwrap();
    let demos = scripted_demos(&compiled, Quality::Better, 1, 0);
    let out = tempfile::tempdir().unwrap();
    let config = TrainConfig {
        learner: LearnerConfig {
            hidden: vec![64, 64],
            batch: 32,
            ..LearnerConfig::new(Algorithm::CiqlA)
        },
        updates: 40,
        warmup_steps: 100,
        screen_every: 0,
        test_episodes: 0,
        ..TrainConfig::new(Algorithm::CiqlA)
    };
    let run = out.path().join("run");
    let compute = Compute { device: tch::Device::Cpu, threads: 1 };
    train::train(
        train::Run {
            compiled: &compiled,
            demos: &demos,
            config: &config,
            compute,
            out: &run,
            resume: false,
        },
        |_| true,
    )
    .unwrap();

    let videos = out.path().join("videos");
    let eval = std::process::Command::new(env!("CARGO_BIN_EXE_ciqld"))
        .args(["eval", "--checkpoint", run.join("last").to_str().unwrap()])
        .args(["--episodes", "2", "--horizon", "60", "--json", "--video", videos.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(eval.status.success(), "{eval:?}");
    let report: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let listed = report["videos"].as_array().unwrap();
    assert_eq!(listed.len(), 2, "{report}");
    let picture_bytes = |f: &Image| (f.height - BAND_HEIGHT) * f.width * 3;
    for (i, entry) in listed.iter().enumerate() {
        let path = videos.join(format!("episode-{i:03}.mp4"));
        assert_eq!(entry["path"], path.to_str().unwrap());
        let decoded = mp4::decode(&std::fs::read(&path).unwrap()).unwrap();
        // One frame per action: the horizon, or fewer where the cube was lifted.
        let frames = entry["frames"].as_u64().unwrap() as usize;
        assert_eq!(decoded.frames.len(), frames);
        assert!(frames == 60 || entry["lifted"] == true, "{entry}");
        assert!((decoded.fps - 20.0).abs() < 1e-6);
        let (first, last) = (&decoded.frames[0], decoded.frames.last().unwrap());
        assert_eq!((first.width, first.height), (384, 288 + BAND_HEIGHT));
        // Every frame differs from the one before (the caption's step at least) ...
        assert!(decoded.frames.windows(2).all(|w| w[0].rgb != w[1].rgb));
        // ... and the picture itself changes: the arm moves.
        let n = picture_bytes(first);
        let moved = first.rgb[..n]
            .iter()
            .zip(&last.rgb[..n])
            .map(|(a, b)| f64::from(a.abs_diff(*b)))
            .sum::<f64>()
            / n as f64;
        assert!(moved > 1.0, "episode {i}: the picture hardly changed ({moved:.2} per byte)");
    }
    // A camera the scene lacks is refused by name, before anything is written.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_ciqld"))
        .args(["eval", "--checkpoint", run.join("last").to_str().unwrap(), "--episodes", "1"])
        .args(["--video", out.path().join("none").to_str().unwrap(), "--camera", "topview"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--camera[0]: unknown camera \"topview\""),
        "{bad:?}"
    );
}
