//! The registered environments on the scenes composed from the installed assets: no data
//! needed, so these always run.
use ciql_server::sim::env::{EnvConfig, Step};
use ciql_server::sim::pool::EnvPool;
use ciql_server::sim::registry::{CompiledEnv, ENV_IDS};
use ciql_server::sim::scene;

fn compiled(id: &str) -> CompiledEnv {
    CompiledEnv::build(id, 0, &scene::assets_dir()).unwrap()
}

/// Deterministic pseudo-random actions in [-1, 1] (an LCG, so the test owns its stream).
fn actions(seed: u64, n: usize) -> Vec<[f64; 7]> {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            std::array::from_fn(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((x >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
        })
        .collect()
}

fn rollout(compiled: &CompiledEnv, seed: u64, steps: usize) -> (Vec<f64>, Vec<Step>) {
    let mut env = compiled.instance(EnvConfig::default()).unwrap();
    let first = env.reset(seed);
    let steps = actions(seed, steps).iter().map(|a| env.step(a)).collect();
    (first, steps)
}

#[test]
fn the_same_seed_gives_a_bit_identical_rollout_and_another_seed_does_not() {
    for id in ENV_IDS {
        let c = compiled(id);
        let a = rollout(&c, 7, 30);
        let b = rollout(&c, 7, 30);
        assert_eq!(a, b, "{id}");
        let other = rollout(&c, 8, 30);
        assert_ne!(a.0, other.0, "{id}");
    }
}

#[test]
fn observations_have_the_spec_size_and_reward_terms_add_up() {
    for id in ENV_IDS {
        let c = compiled(id);
        let (first, steps) = rollout(&c, 3, 25);
        assert_eq!(first.len(), c.spec.observation_size);
        for s in &steps {
            assert_eq!(s.observation.len(), c.spec.observation_size);
            assert!(s.observation.iter().all(|v| v.is_finite()), "{id}");
            assert!((0.0..=1.0).contains(&s.reward.total()), "{id}: {:?}", s.reward);
            if id == "iiwa-lift-v1" && !s.success {
                // The shaped Lift reward from the observation (../shared/ref/LIFT-ENV.md):
                // reaching (1 - tanh(10 d)) / 2.25, d = |gripper_to_cube_pos| (obs 7:10), plus
                // 0.25 / 2.25 while grasping; the terms add up to it.
                let d = s.observation[7..10].iter().map(|v| v * v).sum::<f64>().sqrt();
                let reach = (1.0 - (10.0 * d).tanh()) / 2.25;
                assert!(
                    (s.reward.get("reach") - reach).abs() < 1e-9,
                    "{id}: reach {} vs {reach} at d = {d}",
                    s.reward.get("reach")
                );
                assert!(
                    [0.0, 0.25 / 2.25].iter().any(|g| (s.reward.get("grasp") - g).abs() < 1e-12),
                    "{:?}",
                    s.reward
                );
                assert!(
                    (s.reward.total()
                        - (s.reward.get("reach") + s.reward.get("grasp") + s.reward.get("lift")))
                    .abs()
                        < 1e-12
                );
            }
        }
        assert_eq!(steps.last().unwrap().steps, 25);
    }
}

#[test]
fn lift_reset_places_the_cube_on_the_table_within_3_cm_of_its_centre() {
    let c = compiled("iiwa-lift-v1");
    let mut env = c.instance(EnvConfig::default()).unwrap();
    let cube = c.spec.slice("cube_pos").unwrap();
    for seed in 0..20 {
        let obs = env.reset(seed);
        let p = &obs[cube.clone()];
        assert!(p[0].abs() <= 0.03 + 1e-12 && p[1].abs() <= 0.03 + 1e-12, "seed {seed}: {p:?}");
        // Resting height (0.8 + half size in [0.020, 0.022]) plus robosuite's 1 cm.
        assert!((0.83 - 1e-9..=0.832 + 1e-9).contains(&p[2]), "seed {seed}: z {}", p[2]);
    }
}

#[test]
fn stack_reset_keeps_the_cubes_apart_and_within_8_cm() {
    let c = compiled("iiwa-stack-v1");
    let mut env = c.instance(EnvConfig::default()).unwrap();
    let (a, b) = (c.spec.slice("cubeA_pos").unwrap(), c.spec.slice("cubeB_pos").unwrap());
    for seed in 0..20 {
        let obs = env.reset(seed);
        let (pa, pb) = (&obs[a.clone()], &obs[b.clone()]);
        assert!(pa[..2].iter().chain(&pb[..2]).all(|v| v.abs() <= 0.08 + 1e-12), "seed {seed}");
        let gap = (pa[0] - pb[0]).hypot(pa[1] - pb[1]);
        assert!(gap > 0.02f64.hypot(0.02) + 0.025f64.hypot(0.025), "seed {seed}: {gap}");
    }
}

#[test]
fn the_horizon_truncates_and_success_is_not_termination() {
    let c = compiled("iiwa-lift-v1");
    let mut env = c.instance(EnvConfig { horizon: 10, ..EnvConfig::default() }).unwrap();
    env.reset(1);
    let steps: Vec<Step> = actions(1, 10).iter().map(|a| env.step(a)).collect();
    assert!(steps[..9].iter().all(|s| !s.truncated));
    assert!(steps[9].truncated);
    // Truncation is reported, never enforced: the caller decides to reset.
    let after = env.step(&[0.0; 7]);
    assert_eq!(after.steps, 11);
    assert_eq!(c.spec.horizon, 500);
}

#[test]
fn a_pool_steps_its_environments_in_parallel_exactly_as_one_by_one() {
    let c = compiled("iiwa-lift-v1");
    let seeds: Vec<u64> = (0..4).collect();
    let plans: Vec<Vec<[f64; 7]>> = seeds.iter().map(|&s| actions(s, 15)).collect();
    let mut pool = EnvPool::new(&c, 4, 2, EnvConfig::default()).unwrap();
    let mut pooled = vec![pool.reset(&seeds)];
    for t in 0..15 {
        let step: Vec<[f64; 7]> = plans.iter().map(|p| p[t]).collect();
        pooled.push(pool.step(&step).into_iter().map(|s| s.observation).collect());
    }
    for (i, &seed) in seeds.iter().enumerate() {
        let (first, steps) = rollout(&c, seed, 15);
        assert_eq!(pooled[0][i], first);
        for t in 0..15 {
            assert_eq!(pooled[t + 1][i], steps[t].observation, "env {i} step {t}");
        }
    }
}

#[test]
fn the_composed_scene_travels_as_portable_mjcf_and_compiles_back_to_the_same_dynamics() {
    for id in ENV_IDS {
        let c = compiled(id);
        assert!(
            c.model_xml.contains("file=\"robosuite/models/assets/robots/iiwa/meshes/"),
            "{id}: asset paths are not portable"
        );
        let reloaded = CompiledEnv::recorded(id, &c.model_xml, &scene::assets_dir()).unwrap();
        let (a, b) = (c.model.ffi(), reloaded.model.ffi());
        assert_eq!(
            (a.nq, a.nv, a.nu, a.nbody, a.ngeom),
            (b.nq, b.nv, b.nu, b.nbody, b.ngeom),
            "{id}"
        );
        // MJCF prints numbers to a finite precision, so the reloaded scene agrees closely,
        // not to the bit.
        let (a, b) = (rollout(&c, 5, 20), rollout(&reloaded, 5, 20));
        let worst = a
            .1
            .iter()
            .zip(&b.1)
            .flat_map(|(x, y)| x.observation.iter().zip(&y.observation).map(|(p, q)| (p - q).abs()))
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "{id}: observations differ by {worst}");
    }
}

#[test]
fn pressing_the_gripper_into_the_table_counts_one_touch_per_contact() {
    let c = compiled("iiwa-lift-v1");
    let mut env = c.instance(EnvConfig::default()).unwrap();
    env.reset(0);
    let press = |env: &mut ciql_server::sim::env::Env, dz: f64, n: usize| {
        (0..n).map(|_| env.step(&[0.0, 0.3, dz, 0.0, 0.0, 0.0, -1.0])).last().unwrap()
    };
    // Sideways and down, away from the cube, until the fingers meet the table top.
    let down = press(&mut env, -1.0, 40);
    assert_eq!(down.table_touches, 1, "{down:?}");
    let up = press(&mut env, 1.0, 15);
    assert_eq!(up.table_touches, 1);
    let again = press(&mut env, -1.0, 30);
    assert_eq!(again.table_touches, 2);
    assert!(!again.success);
}

#[test]
fn a_snapshot_continues_the_episode_bit_identically_in_another_environment() {
    let c = compiled("iiwa-lift-v1");
    let plan = actions(9, 30);
    let mut a = c.instance(EnvConfig::default()).unwrap();
    a.reset(4);
    for act in &plan[..15] {
        a.step(act);
    }
    let snapshot = a.snapshot();
    let straight: Vec<Step> = plan[15..].iter().map(|act| a.step(act)).collect();
    let mut b = c.instance(EnvConfig::default()).unwrap();
    b.reset(99);
    b.restore(&snapshot).unwrap();
    let resumed: Vec<Step> = plan[15..].iter().map(|act| b.step(act)).collect();
    assert_eq!(straight, resumed);
}

#[test]
fn a_shown_observation_comes_back_from_the_scene_it_poses() {
    // A replay's picture poses the scene from a recorded observation alone (no MuJoCo state):
    // every number the observation holds must come back, in a fresh environment.
    for id in ENV_IDS {
        let c = compiled(id);
        let (_, steps) = rollout(&c, 5, 40);
        let mut fresh = c.instance(EnvConfig::default()).unwrap();
        for step in steps.iter().step_by(7) {
            fresh.show_observation(&step.observation).unwrap();
            let back = fresh.observation();
            let worst =
                back.iter().zip(&step.observation).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-9, "{id}: the shown observation differs by {worst}");
        }
        let err = fresh.show_observation(&[0.0; 3]).unwrap_err().to_string();
        assert!(err.starts_with("observation: expected"), "{err}");
    }
}

#[test]
fn a_replayed_observation_is_pictured_as_the_live_scene_it_came_from() {
    use ciql_server::video::render::Renderer;
    let c = compiled("iiwa-lift-v1");
    let cameras = vec!["frontview".to_owned(), "sideview".to_owned()];
    let mut renderer = Renderer::new(&c.model, &cameras).unwrap();
    let mut live = c.instance(EnvConfig::default()).unwrap();
    live.reset(3);
    let start = renderer.picture(live.data_for_rendering()).unwrap();
    let mut observation = Vec::new();
    for a in actions(3, 25) {
        observation = live.step(&a).observation;
    }
    let moved = renderer.picture(live.data_for_rendering()).unwrap();
    // A fresh environment posed from the observation alone (as a dataset replay does).
    let mut fresh = c.instance(EnvConfig::default()).unwrap();
    fresh.show_observation(&observation).unwrap();
    let shown = renderer.picture(fresh.data_for_rendering()).unwrap();
    assert_eq!((shown.width, shown.height), (2 * 384, 288));
    let same = moved.mean_abs_diff(&shown);
    assert!(same < 0.5, "the replayed picture differs from the live one by {same:.2} per byte");
    // Both are pictures of the workcell that changed as the arm moved, not of an empty sky.
    let arm = start.mean_abs_diff(&moved);
    assert!(arm > 1.0, "25 random actions hardly changed the picture ({arm:.2} per byte)");
}
