"""robosuite 1.5's Lift driving a ciql policy trained on robosuite 1.2.0 recordings.

ciql's ``iiwa-lift-v1`` follows robosuite 1.2.0, the version the human demonstrations were
recorded with. robosuite 1.5 (what ``pip install robosuite`` gives) differs in ways a policy
notices; each was measured against the recorded MuJoCo states (tests/test_robosuite.py):

Observation (:func:`observation` undoes each; every slice then matches to 1e-8):
  - ``gripper_to_cube_pos`` is cube minus grip site in 1.5, grip site minus cube in 1.2.0.
  - The IIWA model of 1.5 turns body ``robot0_right_hand`` a half turn about its z axis
    (``quat="0 0 0 1"``): where 1.5 reports ``robot0_eef_quat`` (x, y, z, w), 1.2.0 reports
    (-y, x, -w, z).
  - The same half turn turns the Robotiq 140 round: 1.5's left finger stands where 1.2.0's
    right one stood. 1.2.0's six gripper joints are 1.5's [right_outer_knuckle,
    right_inner_finger, right_inner_knuckle, finger_joint, left_inner_finger,
    left_inner_knuckle], the two outer knuckles negated (the same map both ways).

Controller (:func:`make_env` configures or restores each):
  - 1.5 takes OSC_POSE deltas in the robot base's frame by default (``input_ref_frame
    "base"``, a site on link 1 that turns with joint 1); 1.2.0 took them in the world frame.
  - 1.2.0 kept the orientation goal when an action's rotation part was exactly zero (roll and
    pitch always are in the recordings, yaw in 85% of steps); 1.5 re-aims it at the current
    orientation every action, so orientation drift is never corrected.
  - 1.5 damps the end effector's velocity relative to that base site (joint 1's rate);
    1.2.0 damped the plain end-effector velocity.
  - 1.2.0 moved the gripper's target by 0.01 at every physics step (0.25 an action, ramping);
    1.5 moves it once per action by the gripper's ``speed``, 0.2 for the Robotiq 140.
  - The recordings used ``hard_reset=False``; 1.5's default is True.
  Replaying the 30 Better demonstrations' actions open loop from their first recorded state,
  all 30 lift the cube in :func:`make_env`'s faithful mode; with the gripper target moving
  0.01 per action (1.5's semantics of the recorded number) none does.

Needs ``pip install ciql[robosuite]`` (robosuite 1.5.2 with MuJoCo 3.3.7, and Gymnasium).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
import numpy.typing as npt

import robosuite as _suite
from robosuite.controllers import load_composite_controller_config
from robosuite.controllers.parts.arm.osc import OperationalSpaceController
from robosuite.controllers.parts.controller import Controller
from robosuite.controllers.parts.gripper.simple_grip import SimpleGripController
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

F64 = npt.NDArray[np.float64]

#: 1.2.0's gripper joint i is ``GRIPPER_SIGN[i] * joint GRIPPER_ORDER[i]`` of 1.5 (and back).
GRIPPER_ORDER = np.array([3, 4, 5, 0, 1, 2])
GRIPPER_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, 1.0, 1.0])

#: The recordings' OSC_POSE (their env_args' controller_configs), in 1.5's keys: 1.2.0's
#: ``control_delta`` is 1.5's ``input_type "delta"``, and 1.2.0 took deltas in the world frame.
RECORDED_OSC: dict[str, Any] = dict(
    type="OSC_POSE",
    input_max=1,
    input_min=-1,
    output_max=[0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
    output_min=[-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
    kp=150,
    damping_ratio=1,
    impedance_mode="fixed",
    kp_limits=[0, 300],
    damping_ratio_limits=[0, 10],
    position_limits=None,
    orientation_limits=None,
    uncouple_pos_ori=True,
    input_type="delta",
    input_ref_frame="world",
    interpolation=None,
    ramp_ratio=0.2,
)

#: The recording's gripper target step per physics step (robosuite 1.2.0).
GRIPPER_SPEED_1_2 = 0.01
#: A shaped, scaled reward at or above this means grasping (the paper's criterion).
GRASP_REWARD = 0.45


def gripper_between_versions(values: npt.ArrayLike) -> F64:
    """Six gripper joint values (or velocities) of one version in the other's arrangement."""
    out: F64 = GRIPPER_SIGN * np.asarray(values, dtype=np.float64)[GRIPPER_ORDER]
    return out


def hand_quat_to_1_2(q: npt.ArrayLike) -> F64:
    """robosuite 1.5's ``robot0_eef_quat`` (x, y, z, w) as robosuite 1.2.0 reports it."""
    x, y, z, w = np.asarray(q, dtype=np.float64)
    return np.array([-y, x, -w, z])


def observation(obs: Mapping[str, npt.ArrayLike]) -> F64:
    """The 50 numbers of ``iiwa-lift-v1`` (1.2.0's order and conventions) from robosuite 1.5's
    Lift observation dictionary (IIWA, ``use_camera_obs=False``)."""
    o = {k: np.asarray(v, dtype=np.float64) for k, v in obs.items()}
    try:
        return np.concatenate(
            [
                o["cube_pos"],
                o["cube_quat"],
                o["robot0_eef_pos"] - o["cube_pos"],
                o["robot0_joint_pos_cos"],
                o["robot0_joint_pos_sin"],
                o["robot0_joint_vel"],
                o["robot0_eef_pos"],
                hand_quat_to_1_2(o["robot0_eef_quat"]),
                gripper_between_versions(o["robot0_gripper_qpos"]),
                gripper_between_versions(o["robot0_gripper_qvel"]),
            ]
        )
    except KeyError as e:
        raise KeyError(f"{e.args[0]}: not in the observation; a robosuite Lift env with robots='IIWA' has it") from None


class _Osc12(OperationalSpaceController):  # type: ignore[misc]
    """OSC_POSE in the world frame with 1.2.0's orientation-goal hold and plain velocity
    damping (what no 1.5 setting gives)."""

    def set_goal(self, action: Any) -> None:
        goal = getattr(self, "goal_ori", None)
        held = None if goal is None else np.array(goal)
        super().set_goal(action)
        if held is not None and not np.any(self.scale_action(action)[3:6] != 0.0):
            self.goal_ori = held

    def run_controller(self) -> Any:
        self.update()
        force = self.kp[:3] * (self.goal_pos - self.ref_pos) - self.kd[:3] * self.ref_pos_vel
        torque = self.kp[3:] * orientation_error(self.goal_ori, self.ref_ori_mat) - self.kd[3:] * self.ref_ori_vel
        lam, lam_pos, lam_ori, nullspace = opspace_matrices(self.mass_matrix, self.J_full, self.J_pos, self.J_ori)
        if self.uncoupling:
            wrench = np.concatenate([lam_pos @ force, lam_ori @ torque])
        else:
            wrench = lam @ np.concatenate([force, torque])
        self.torques = self.J_full.T @ wrench + self.torque_compensation
        self.torques += nullspace_torques(self.mass_matrix, nullspace, self.initial_joint, self.joint_pos, self.joint_vel)
        Controller.run_controller(self)
        return self.torques


class _RampGripper(SimpleGripController):  # type: ignore[misc]
    """1.2.0's gripper: the target (the gripper model's ``current_action``, never reset)
    moves by ``speed`` toward closed (+) or open (-) at every physics step, the two fingers
    with opposite signs, clipped to [-1, 1] and mapped onto the actuators' ranges."""

    model: Any = None
    speed = GRIPPER_SPEED_1_2
    _sign = 0.0

    def set_goal(self, action: Any, set_qpos: Any = None) -> None:
        self._sign = float(np.sign(action[0]))

    def run_controller(self) -> Any:
        m = self.model
        m.current_action = np.clip(m.current_action + np.array([1.0, -1.0]) * self.speed * self._sign, -1.0, 1.0)
        low, high = np.asarray(self.actuator_min), np.asarray(self.actuator_max)
        self.vels = 0.5 * (high + low) + 0.5 * (high - low) * m.current_action
        Controller.run_controller(self)
        return self.vels

    def reset_goal(self) -> None:
        self._sign = 0.0


def _restore_1_2(env: Any, gripper_speed: float) -> None:
    robot = env.robots[0]
    robot.part_controllers["right"].__class__ = _Osc12
    grip = robot.part_controllers["right_gripper"]
    grip.__class__ = _RampGripper
    grip.model, grip.speed = robot.gripper["right"], gripper_speed
    # The composite controller shapes the gripper command once per action: pass it on as is.
    robot.gripper["right"].format_action = lambda a: np.asarray(a, dtype=np.float64)


def _set_gripper_speed(env: Any, speed: float) -> None:
    g = env.robots[0].gripper["right"]
    if type(g).speed != speed:  # a read-only property of the class: subclass this instance's
        g.__class__ = type(type(g).__name__, (type(g),), {"speed": property(lambda self: speed)})


def make_env(faithful: bool = True, gripper_speed: float | None = None, **kwargs: Any) -> Any:
    """robosuite 1.5's Lift with the IIWA, configured as the recordings' robosuite 1.2.0.

    ``faithful=True`` (default): the recordings' OSC_POSE numbers with world-frame deltas,
    and 1.2.0's orientation-goal hold, velocity damping and per-physics-step gripper ramp
    (``gripper_speed`` per physics step, default 0.01), swapped into the controllers after
    every reset (robosuite rebuilds them). ``faithful=False``: the public 1.5 settings only
    (the OSC numbers, world frame, the gripper's speed per action, default 0.25 = 25 x 0.01).
    Other keywords go to ``robosuite.make`` (defaults: no renderer, no camera observations,
    20 Hz, shaped reward, ``hard_reset=False`` as recorded, horizon 500)."""
    config = load_composite_controller_config(robot="IIWA")
    gripper = config["body_parts"]["right"].get("gripper", {"type": "GRIP"})
    config["body_parts"]["right"] = dict(RECORDED_OSC, gripper=gripper)
    args: dict[str, Any] = dict(
        robots="IIWA",
        controller_configs=config,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        control_freq=20,
        reward_shaping=True,
        hard_reset=False,
        horizon=500,
    )
    args.update(kwargs)
    env = _suite.make("Lift", **args)
    speed = gripper_speed if gripper_speed is not None else (GRIPPER_SPEED_1_2 if faithful else 0.25)

    def restore() -> None:
        if faithful:
            _restore_1_2(env, speed)
        else:
            _set_gripper_speed(env, speed)

    reset = env.reset

    def reset_restored(*a: Any, **k: Any) -> Any:
        reset(*a, **k)
        restore()
        return env._get_observations(force_update=True)

    env.reset = reset_restored
    restore()
    return env


def grasped(reward: float) -> bool:
    """The paper's grasp criterion on Lift's shaped, scaled reward."""
    return reward >= GRASP_REWARD


class LiftEnv(gymnasium.Env[F64, F64]):
    """robosuite 1.5's Lift as a Gymnasium environment whose observation is the policy's 50
    numbers (:func:`observation` of :func:`make_env`'s env); ``info`` carries ``grasped`` and
    ``lifted`` (sticky over the episode). Episodes end at ``horizon`` (truncated) or, with
    ``stop_on_lift``, when the cube is lifted (terminated)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, stop_on_lift: bool = True, **kwargs: Any) -> None:
        super().__init__()
        self.env = make_env(**kwargs)
        self.horizon: int = int(self.env.horizon)
        self.stop_on_lift = stop_on_lift
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (50,), np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (7,), np.float64)
        self._steps, self._grasped, self._lifted = 0, False, False

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[F64, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            # robosuite draws the cube's placement and the joints' noise from env.rng, a
            # generator its placement sampler holds too: reseed that object in place.
            self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self._steps, self._grasped, self._lifted = 0, False, False
        return observation(self.env.reset()), {"grasped": False, "lifted": False}

    def step(self, action: npt.ArrayLike) -> tuple[F64, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        obs, reward, _, _ = self.env.step(a)
        self._steps += 1
        self._grasped = self._grasped or grasped(float(reward))
        self._lifted = self._lifted or bool(self.env._check_success())
        terminated = self.stop_on_lift and self._lifted
        truncated = self._steps >= self.horizon
        info = {"grasped": self._grasped, "lifted": self._lifted}
        return observation(obs), float(reward), terminated, truncated, info

    def close(self) -> None:
        self.env.close()
