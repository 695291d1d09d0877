"""An exported policy (ciqld export / ciql policies export) driving robosuite 1.5's Lift
with no ciqld running: onnxruntime in process, robosuite configured and observed as the
recordings (ciql.robosuite). Grasp and lift over N episodes with 95% Wilson intervals; the
same episodes as `robosuite_lift.py --seed S` runs through Act.

    pip install './python[robosuite,onnx]'
    python examples/robosuite_lift_onnx.py EXPORTED_DIR --episodes 50
"""
import argparse

import numpy as np

import ciql.exported
import ciql.gym
import ciql.robosuite

p = argparse.ArgumentParser()
p.add_argument("folder")
p.add_argument("--episodes", type=int, default=50)
p.add_argument("--seed", type=int, default=0)
p.add_argument("--horizon", type=int, default=500)
a = p.parse_args()

policy = ciql.exported.load(a.folder)
episodes = ciql.gym.rollout(ciql.robosuite.LiftEnv(horizon=a.horizon), policy, a.episodes, seed=a.seed)
ms = np.concatenate([e.act_s for e in episodes]) * 1e3
n = len(episodes)
for what in ("grasped", "lifted"):
    k = sum(getattr(e, what) for e in episodes)
    low, high = ciql.gym.wilson(k, n)
    print(f"{what}: {100 * k / n:.0f}% [{100 * low:.0f}, {100 * high:.0f}] of {n}")
print(f"onnxruntime action: p50 {np.percentile(ms, 50):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms")
