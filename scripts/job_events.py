"""A finished job's screenings and re-tests, read through the product (`ciql --json watch ID`).

Shared by the replay scripts. Set CIQL to the client's path and CIQL_ADDR to the server, as
for ciql itself. The orders mirror server/src/learn/protocol.rs: `screen_key` ranks screened
checkpoints (lifts, then grasps, then the later), `served` picks the re-test to serve (grasps,
then lifts, then the earlier).
"""
import json
import os
import subprocess


def events(job):
    cmd = [os.environ.get("CIQL", "ciql"), "--json", "watch", str(job)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def count(rate, episodes):
    return round(rate * episodes)


def counts(evaluation):
    """(lifts, grasps) of an evaluation event's body."""
    n = evaluation["episodes"]
    return count(evaluation["lift_success_rate"], n), count(evaluation["grasp_success_rate"], n)


def protocol(job):
    """(budget, config, screenings [(step, (lifts, grasps))], tests [event bodies])."""
    screenings, tests, budget, config = [], [], None, {}
    for e in events(job):
        body = e["body"]
        if e["type"] == "snapshot":
            budget = body["updates"]
            config = body.get("config", {})
        elif e["type"] == "screened":
            screenings.append((body["step"], counts(body["evaluation"])))
        elif e["type"] == "tested":
            tests.append(body)
    if not tests:
        raise SystemExit(f"job {job} has no re-test: it has not finished its protocol")
    return budget, config, screenings, tests


def served(tests):
    """The re-test the product serves: the most grasps, then lifts, then the earlier."""
    def key(t):
        lifts, grasps = counts(t["evaluation"])
        return grasps, lifts, -t["step"]

    return max(tests, key=key)
