#!/usr/bin/env python3
"""What a `patience` setting would have done to finished jobs, replayed from their events.

    scripts/replay_patience.py [--patience 20000,50000,100000] JOB_ID...

Reads each job's events through the product (`ciql --json watch ID`; set CIQL to the client's
path and CIQL_ADDR to the server, as for ciql itself) and applies the rule of
server/src/learn/protocol.rs (`patience_spent`) to its screenings: the run stops at the first
screening `patience` or more updates after the best so far (the first to reach the most lifts,
then grasps). It prints where each job would have stopped and whether its served checkpoint
(the best re-tested) comes at or before the stop. Where it does, the job's re-tested best with
that patience is at least what it was: the updates up to the stop are the same, the served
checkpoint is still among the kept ones there (its screening ranked it in the top `keep_top` of
more screenings), and a re-test depends only on the checkpoint.
"""
import argparse

from job_events import protocol, served


def replay(job):
    budget, _, screenings, tests = protocol(job)
    return budget, screenings, served(tests)


def stop_at(screenings, patience, budget):
    best = None
    for step, key in screenings:
        if best is None or key > best[1]:
            best = (step, key)
        if step - best[0] >= patience:
            return step, best[0]
    return budget, best[0] if best else None


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patience", default="20000,30000,50000,75000,100000")
    parser.add_argument("jobs", nargs="+", type=int)
    args = parser.parse_args()
    runs = {job: replay(job) for job in args.jobs}
    for patience in map(int, args.patience.split(",")):
        ran = full = kept = 0
        lines = []
        for job, (budget, screenings, served) in runs.items():
            stop, best = stop_at(screenings, patience, budget)
            ok = served["step"] <= stop and not (served["last"] and stop < budget)
            ran, full, kept = ran + stop, full + budget, kept + ok
            rate = served["evaluation"]["grasp_success_rate"]
            lines.append(
                f"  job {job}: stops at {stop} of {budget} (best screening {best}); served "
                f"{served['step']} ({100 * rate:.1f}%) {'kept' if ok else 'NOT before the stop'}"
            )
        print(
            f"patience {patience}: {ran} of {full} updates ({100 * ran / full:.0f}%), "
            f"the served checkpoint before the stop in {kept} of {len(runs)}"
        )
        print("\n".join(lines))


if __name__ == "__main__":
    main()
