"""A served policy in a Gymnasium loop, for environments whose observation is already the
policy's (``ciql.robosuite.LiftEnv``, or the user's own env built to the policy's spec)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from . import errors
from .policy import RemotePolicy


class PolicySpaces(gymnasium.Wrapper[Any, Any, Any, Any]):
    """Checks that ``env`` observes and acts as ``policy.spec`` says (shapes), and clips
    every action to the policy's bounds [-1, 1] before the env sees it."""

    def __init__(self, env: gymnasium.Env[Any, Any], policy: RemotePolicy) -> None:
        super().__init__(env)
        spec = policy.spec
        obs, act = env.observation_space.shape, env.action_space.shape
        if obs != (spec.observation_size,):
            raise errors.InvalidArgument(
                f"observation_space: shape {obs}, but {spec.env} observes ({spec.observation_size},)"
            )
        if act != (spec.action_size,):
            raise errors.InvalidArgument(
                f"action_space: shape {act}, but {spec.env} acts with ({spec.action_size},)"
            )
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (spec.action_size,), np.float64)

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


def rollout(env: gymnasium.Env[Any, Any], policy: RemotePolicy, episodes: int, seed: int = 0) -> list[Episode]:
    """Runs ``episodes`` episodes (seeds ``seed``, ``seed + 1``, ...) with the policy's
    actions, one Control stream for each; ``grasped``/``lifted`` are read from ``info`` where
    the env reports them. ``act_s`` is each step's round trip to ciqld, seconds."""
    import time

    env = PolicySpaces(env, policy)
    out = []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        ret, steps, times = 0.0, 0, []
        with policy.control() as loop:
            while True:
                t = time.perf_counter()
                action = loop.step(obs)
                times.append(time.perf_counter() - t)
                obs, reward, terminated, truncated, info = env.step(action)
                ret += float(reward)
                steps += 1
                if terminated or truncated:
                    break
        out.append(
            Episode(seed + i, steps, ret, bool(info.get("grasped", False)), bool(info.get("lifted", False)), tuple(times))
        )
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
