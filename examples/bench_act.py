"""Act from Python on loopback: the round trip of one observation (p50, p99) and actions
per second with batches, through the SDK (Act) and over one Control stream.

    python examples/bench_act.py --addr 127.0.0.1:50051 --policy 1 [--token T]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import ciql


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--addr", default="127.0.0.1:50051")
    p.add_argument("--token", default=None)
    p.add_argument("--policy", type=int, required=True)
    p.add_argument("--calls", type=int, default=2000, help="single-observation calls timed")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--seconds", type=float, default=3.0, help="time spent on batched calls")
    a = p.parse_args()

    client = ciql.connect(a.addr, token=a.token)
    policy = client.policy(a.policy)
    rng = np.random.default_rng(0)
    obs = rng.normal(0, 0.1, (a.batch, policy.spec.observation_size)).astype(np.float32)

    for _ in range(100):  # warm the channel and ciqld's policy cache
        policy.act(obs[0])
    times = []
    for i in range(a.calls):
        t = time.perf_counter()
        policy.act(obs[i % a.batch])
        times.append(time.perf_counter() - t)
    ms = np.array(times) * 1e3
    print(f"Act, 1 observation: p50 {np.percentile(ms, 50):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms, "
          f"max {ms.max():.3f} ms over {a.calls} calls")

    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < a.seconds:
        policy.act(obs)
        calls += 1
    dt = time.perf_counter() - start
    print(f"Act, batches of {a.batch}: {calls * a.batch / dt:,.0f} actions/s ({calls / dt:.0f} calls/s)")

    with policy.control() as loop:
        for i in range(a.calls):
            loop.step(obs[i % a.batch])
    ms = np.array(loop.latencies_s[100:]) * 1e3
    print(f"Control, 1 observation a tick: p50 {np.percentile(ms, 50):.3f} ms, "
          f"p99 {np.percentile(ms, 99):.3f} ms over {len(ms)} ticks")


if __name__ == "__main__":
    main()
