#!/usr/bin/env python3
"""What a smaller `keep_top`, or another order of the screenings, would have served.

    scripts/replay_keep.py [--keep 1,2,3,5] JOB_ID...

Reads each finished job's events through the product (`ciql --json watch ID`; set CIQL and
CIQL_ADDR as for ciql) and replays the choice of server/src/learn/protocol.rs on them. A job
run with `--keep-top K` re-tested its K best screened checkpoints and its last; the K' best
under the same order (lifts, then grasps, then the later: `screen_key`) are the first K' of
those, so the checkpoint a run with `--keep-top K'` would have served (the best re-test of its
kept ones and the last, as `best_test` picks) is read off the same re-tests: the updates and
screenings do not depend on keep_top, and a re-test depends only on its checkpoint. The same
goes for the order that breaks ties towards the earlier checkpoint, where its K' best are among
the K re-tested (the script says where they are not).
"""
import argparse

from job_events import protocol, served


def ranked(screenings, later_first):
    sign = 1 if later_first else -1
    return [s for s, _ in sorted(screenings, key=lambda x: (x[1], sign * x[0]), reverse=True)]


def pct(test):
    return 100 * test["evaluation"]["grasp_success_rate"]


def replay(job, keeps):
    budget, config, screenings, tests = protocol(job)
    by_step = {t["step"]: t for t in tests}
    screened = dict(screenings)
    last = [t for t in tests if t["last"]]
    kept = config.get("keep_top") or len(tests) - 1
    rows = []
    for rule, later_first in (("later on ties", True), ("earlier on ties", False)):
        order = ranked(screenings, later_first)
        for k in [k for k in keeps if k < kept] + [kept]:
            top = order[:k]
            missing = [s for s in top if s not in by_step]
            if missing:
                rows.append(f"  {rule}, keep {k}: not replayable ({missing} not re-tested)")
                continue
            pick = served([by_step[s] for s in top] + last)
            rows.append(
                f"  {rule}, keep {k}: serves {pick['step']}{' (last)' if pick['last'] else ''}"
                f" at {pct(pick):.1f}% of {pick['evaluation']['episodes']}"
            )
    best = served(tests)
    head = (
        f"job {job} ({config.get('learner', {}).get('algorithm')}, seed {config.get('seed')}, "
        f"batch {config.get('learner', {}).get('batch')}, {budget} updates, keep_top "
        f"{config.get('keep_top')}): re-tested "
        + ", ".join(
            f"{t['step']}{' (last)' if t['last'] else ''} {pct(t):.1f}"
            + (f" (screened {screened[t['step']][0]} lifts)" if t["step"] in screened else "")
            for t in tests
        )
        + f"; best {best['step']} {pct(best):.1f}%"
    )
    return head, rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", default="1,2,3,5")
    parser.add_argument("jobs", nargs="+", type=int)
    args = parser.parse_args()
    keeps = sorted(set(map(int, args.keep.split(","))))
    for job in args.jobs:
        head, rows = replay(job, keeps)
        print(head)
        print("\n".join(rows))


if __name__ == "__main__":
    main()
