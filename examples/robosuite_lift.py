"""A ciql policy driving robosuite 1.5's own Lift through the SDK, without anything of
ciqld but Act: grasp and lift over N episodes with 95% Wilson intervals and the round trip
of each action, beside ciqld's evaluation of the same policy on as many of its episodes.

    pip install './python[robosuite]'
    python examples/robosuite_lift.py --addr 127.0.0.1:50051 --policy 1 --episodes 100
"""
import argparse

import numpy as np

import ciql
import ciql.gym
import ciql.robosuite

p = argparse.ArgumentParser()
p.add_argument("--addr", default="127.0.0.1:50051")
p.add_argument("--token", default=None)
p.add_argument("--policy", type=int, required=True)
p.add_argument("--episodes", type=int, default=100)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--horizon", type=int, default=500)
p.add_argument("--literal", action="store_true", help="robosuite 1.5's controllers (faithful=False)")
a = p.parse_args()

client = ciql.connect(a.addr, token=a.token)
policy = client.policy(a.policy)
env = ciql.robosuite.LiftEnv(horizon=a.horizon, faithful=not a.literal)
episodes = ciql.gym.rollout(env, policy, a.episodes, seed=a.seed)
ms = np.concatenate([e.act_s for e in episodes]) * 1e3


def rate(k: int, n: int) -> str:
    low, high = ciql.gym.wilson(k, n)
    return f"{100 * k / n:.0f}% [{100 * low:.0f}, {100 * high:.0f}] of {n}"


print(f"robosuite 1.5 Lift: grasp {rate(sum(e.grasped for e in episodes), len(episodes))}, "
      f"lift {rate(sum(e.lifted for e in episodes), len(episodes))}; "
      f"Act round trip p50 {np.percentile(ms, 50):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms")
# Episodes neither screening (seeds from 2^40) nor the re-test (from 2^41) chose the checkpoint on.
own = client.policies.evaluate(a.policy, episodes=a.episodes, seed=2**42, horizon=a.horizon).evaluation
print(f"ciqld's own env:    grasp {rate(round(own.grasp_success_rate * own.episodes), own.episodes)}, "
      f"lift {rate(round(own.lift_success_rate * own.episodes), own.episodes)}")
