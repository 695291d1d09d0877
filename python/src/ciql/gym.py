"""A served policy in a Gymnasium loop, for environments whose observation is already the
policy's (``ciql.robosuite.LiftEnv``, or the user's own env built to the policy's spec)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from . import errors
from .exported import ExportedPolicy
from .policy import RemotePolicy

Policy = RemotePolicy | ExportedPolicy


def _sizes(policy: Policy) -> tuple[str, int, int]:
    if isinstance(policy, RemotePolicy):
        return policy.spec.env, policy.spec.observation_size, policy.spec.action_size
    return policy.meta["env"]["id"], policy.observation_size, policy.action_size


class PolicySpaces(gymnasium.Wrapper[Any, Any, Any, Any]):
    """Checks that ``env`` observes and acts as the policy's environment does (shapes), and
    clips every action to the policy's bounds [-1, 1] before the env sees it."""

    def __init__(self, env: gymnasium.Env[Any, Any], policy: Policy) -> None:
        super().__init__(env)
        name, n_obs, n_act = _sizes(policy)
        obs, act = env.observation_space.shape, env.action_space.shape
        if obs != (n_obs,):
            raise errors.InvalidArgument(f"observation_space: shape {obs}, but {name} observes ({n_obs},)")
        if act != (n_act,):
            raise errors.InvalidArgument(f"action_space: shape {act}, but {name} acts with ({n_act},)")
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (n_act,), np.float64)

    def step(self, action: Any) -> Any:
        return self.env.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))


@dataclass(frozen=True)
class Episode:
    seed: int
    steps: int
    ret: float
    grasped: bool
    lifted: bool
    act_s: tuple[float, ...]


def _episode(env: gymnasium.Env[Any, Any], act: Any, seed: int) -> Episode:
    obs, info = env.reset(seed=seed)
    ret, steps, times = 0.0, 0, []
    while True:
        t = time.perf_counter()
        action = act(obs)
        times.append(time.perf_counter() - t)
        obs, reward, terminated, truncated, info = env.step(action)
        ret += float(reward)
        steps += 1
        if terminated or truncated:
            break
    return Episode(seed, steps, ret, bool(info.get("grasped", False)), bool(info.get("lifted", False)), tuple(times))


def rollout(env: gymnasium.Env[Any, Any], policy: Policy, episodes: int, seed: int = 0) -> list[Episode]:
    """Runs ``episodes`` episodes (seeds ``seed``, ``seed + 1``, ...) with the policy's
    deterministic actions: a served policy over one Control stream per episode, an exported
    one in process. ``grasped``/``lifted`` are read from ``info`` where the env reports
    them; ``act_s`` is each step's time to the action (for a served policy the round trip
    to ciqld), seconds."""
    wrapped = PolicySpaces(env, policy)
    out = []
    for i in range(episodes):
        if isinstance(policy, RemotePolicy):
            with policy.control() as loop:
                out.append(_episode(wrapped, loop.step, seed + i))
        else:
            out.append(_episode(wrapped, policy.act, seed + i))
    return out


def wilson(successes: int, n: int) -> tuple[float, float]:
    """The 95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    z = 1.959963984540054
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))
