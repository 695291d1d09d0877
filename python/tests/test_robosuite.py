"""ciql.robosuite against the recordings: robosuite 1.5.2 put in each recorded MuJoCo state
observes, through ciql.robosuite.observation, the recorded 50 numbers; and the faithful
env replays the recorded actions as the recording did (the cube lifted)."""

from __future__ import annotations

from typing import Any

import h5py
import mujoco
import numpy as np
import pytest

import ciql
import ciql.robosuite as crs

from conftest import human_file

SLICES = {
    "cube_pos": (0, 3), "cube_quat": (3, 7), "gripper_to_cube_pos": (7, 10),
    "joint_pos_cos": (10, 17), "joint_pos_sin": (17, 24), "joint_vel": (24, 31),
    "eef_pos": (31, 34), "eef_quat": (34, 38), "gripper_qpos": (38, 44), "gripper_qvel": (44, 50),
}
TABLE_TOP = 0.8


def demos(n: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(MuJoCo states, observations, actions) of the Better demonstrations, in file order."""
    with h5py.File(human_file("better_30.sim.hdf5")) as sim, h5py.File(human_file("better_30.obs.hdf5")) as obs:
        names = sorted(sim["data"], key=lambda s: int(s.split("_")[1]))[:n]
        return [(sim["data"][k]["states"][:], obs["data"][k]["states"][:], sim["data"][k]["actions"][:]) for k in names]


def put_state(env: Any, state: np.ndarray, poses_one_step_back: bool) -> None:
    """A recorded [time, qpos(20), qvel(19)] into robosuite 1.5's sim (same joint layout, the
    gripper's joints mirrored). robosuite reads poses right after mj_step, so a recorded
    observation's poses are the kinematics of qpos one physics step back."""
    m, d = env.sim.model._model, env.sim.data._data
    q, v = state[1:21].copy(), state[21:40].copy()
    q[7:13], v[7:13] = crs.gripper_between_versions(q[7:13]), crs.gripper_between_versions(v[7:13])
    d.time, d.qvel[:], d.act[:] = state[0], v, 0
    if poses_one_step_back:
        back = q.copy()
        mujoco.mj_integratePos(m, back, v, -m.opt.timestep)
        d.qpos[:] = back
        mujoco.mj_forward(m, d)
        d.qpos[:] = q
    else:
        d.qpos[:] = q
        mujoco.mj_forward(m, d)


@pytest.fixture(scope="module")
def better() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return demos()


def test_recorded_states_observe_the_recorded_50_numbers(better: Any) -> None:
    env = crs.make_env()
    env.reset()
    worst = dict.fromkeys(SLICES, 0.0)
    steps = 0
    for states, observations, _ in better:
        for state, recorded in zip(states, observations):
            put_state(env, state, poses_one_step_back=True)
            mapped = crs.observation(env._get_observations(force_update=True))
            for name, (a, b) in SLICES.items():
                worst[name] = max(worst[name], float(np.abs(mapped[a:b] - recorded[a:b]).max()))
            steps += 1
    env.close()
    assert steps == 3924
    assert all(e < 1e-6 for e in worst.values()), worst


def replay(env: Any, states: np.ndarray, observations: np.ndarray, actions: np.ndarray) -> tuple[float, bool]:
    """Open loop from the first recorded state: the end effector's distance from the
    recorded one after 20 actions, and whether the cube ends lifted."""
    env.reset()
    put_state(env, states[0], poses_one_step_back=False)
    robot = env.robots[0]
    robot.part_controllers["right"].update_initial_joints(states[0][1:8].copy())
    # The recordings' first state is one (opening) action after a reset that kept the last
    # episode's closed gripper target (hard_reset=False): 1 - 25 x 0.01.
    robot.gripper["right"].current_action = np.array([1.0, -1.0]) * 0.75
    err20, z = 0.0, 0.0
    for k, a in enumerate(actions, 1):
        o, *_ = env.step(a)
        mapped = crs.observation(o)
        if k == 20:
            err20 = float(np.linalg.norm(mapped[31:34] - observations[20][31:34]))
        z = float(mapped[2])
    return err20, z > TABLE_TOP + 0.04


def test_the_faithful_env_replays_the_recordings_and_1_5_gripper_semantics_do_not(better: Any) -> None:
    faithful = crs.make_env()
    results = [replay(faithful, *d) for d in better[:10]]
    faithful.close()
    assert all(lifted for _, lifted in results), results
    assert float(np.median([e for e, _ in results])) < 0.005, results
    # robosuite 1.5 moves the gripper target once per action: the recorded 0.01 taken at
    # 1.5's word never closes the gripper in time.
    literal = crs.make_env(faithful=False, gripper_speed=0.01)
    assert not any(replay(literal, *d)[1] for d in better[:3])
    literal.close()


def test_lift_env_is_a_gymnasium_env_observing_the_policys_layout() -> None:
    import gymnasium

    env = crs.LiftEnv()
    assert isinstance(env, gymnasium.Env)
    first, info = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first, again)
    assert first.shape == (50,) and not info["lifted"]
    # The cube starts on the table (robosuite places it 1 cm above its resting height).
    assert TABLE_TOP + 0.02 < first[2] < TABLE_TOP + 0.035
    np.testing.assert_allclose(first[7:10], first[31:34] - first[0:3])
    obs, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert obs.shape == (50,) and 0 <= reward <= 1 and not (terminated or truncated)
    env.close()


def test_a_served_policy_drives_robosuite_through_the_gym_wrapper(client: Any, trained: int) -> None:
    import ciql.gym

    policy = client.policy(trained)
    episodes = ciql.gym.rollout(crs.LiftEnv(horizon=15), policy, 2, seed=5)
    assert [e.steps for e in episodes] == [15, 15] and [e.seed for e in episodes] == [5, 6]
    assert all(len(e.act_s) == 15 for e in episodes)

    class Wrong(crs.LiftEnv):
        def __init__(self) -> None:
            super().__init__(horizon=5)
            import gymnasium

            self.observation_space = gymnasium.spaces.Box(-1, 1, (49,))

    with pytest.raises(ciql.errors.InvalidArgument, match=r"observation_space: shape \(49,\)"):
        ciql.gym.rollout(Wrong(), policy, 1)
