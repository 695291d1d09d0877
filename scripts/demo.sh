#!/usr/bin/env bash
# `make demo`: the main job end to end on the embedded default (SQLite, local files).
# Starts a release ciqld (token required) on a fresh data folder under out/demo, then with
# ciql: generates Better, Worse and Failed demonstrations, uploads them, scores them, trains
# CIQL-A and IQ-Learn on the same mix, watches both, evaluates both side by side, writes the
# plots, queries an action and the rewards, records a video of each policy and replays of
# the demonstrations, draws the learning curves, and stops the server.
# DEMO_UPDATES (default 4000) sets the training budget of each job.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out="$root/out/demo"
ciqld="$root/target/release/ciqld"
ciql="$root/target/release/ciql"
updates="${DEMO_UPDATES:-4000}"
rm -rf "$out"
mkdir -p "$out/plots"
started=$(date +%s)

step() { echo; echo "demo: $*"; }
# The first `"id":N` of a JSON document.
id_of() { grep -o '"id":[0-9]*' | head -n 1 | cut -d: -f2; }

export CIQL_TOKEN
CIQL_TOKEN=$(head -c 18 /dev/urandom | od -An -tx1 | tr -d ' \n')
"$ciqld" serve --addr 127.0.0.1:0 --data-dir "$out/data" > "$out/ciqld.out" 2> "$out/ciqld.log" &
server=$!
trap 'kill "$server" 2>/dev/null || true' EXIT
for _ in $(seq 1 600); do
  grep -q '^ciqld: listening on ' "$out/ciqld.out" 2>/dev/null && break
  kill -0 "$server" 2>/dev/null || { cat "$out/ciqld.log" >&2; echo "demo: ciqld exited early" >&2; exit 1; }
  sleep 0.1
done
export CIQL_ADDR="http://$(sed -n 's/^ciqld: listening on //p' "$out/ciqld.out")"
echo "demo: ciqld is listening on $CIQL_ADDR (data in ${out#"$root"/}/data; every call carries CIQL_TOKEN)"
"$ciql" health
"$ciql" info

step "the scripted demonstrator records Better (10), Worse (10) and Failed (10) demonstrations as robosuite HDF5 files"
for quality in better worse failed; do
  "$ciqld" demos generate --quality "$quality" --count 10 --seed 100 --out "$out/demos" --json
done

step "upload them (the HDF5 layout is detected on the server)"
"$ciql" upload "$out/demos/better_10.obs.hdf5" "$out/demos/worse_10.obs.hdf5" "$out/demos/failed_10.obs.hdf5"
better=$("$ciql" datasets show better_10 --json | id_of)
worse=$("$ciql" datasets show worse_10 --json | id_of)
failed=$("$ciql" datasets show failed_10 --json | id_of)
mix=$("$ciql" datasets combine --name better-worse-failed-30 "$better" "$worse" "$failed" --json | id_of)
"$ciql" datasets list

step "score every transition's confidence (noise angle theta_n = 60 degrees)"
"$ciql" score "$mix" --plot "$out/plots"

step "train CIQL-A and IQ-Learn on the same mix, $updates updates each, seed 0"
# The authors' protocol, shrunk: screened every quarter of the run, the best 2 screened kept,
# they and the last re-tested on 10 held-out episodes; the policy serves the best re-tested.
common=(--dataset "$mix" --updates "$updates" --screen-every "$((updates / 4))" --keep-top 2 --test-seeds 1 --test-episodes 10 --report-every 200 --checkpoint-every 2000)
ciql_a=$("$ciql" train --algorithm ciql-a --name demo-ciql-a "${common[@]}" --json | id_of)
iq=$("$ciql" train --algorithm iq-learn --name demo-iq-learn "${common[@]}" --json | id_of)
"$ciql" jobs
"$ciql" watch "$ciql_a"
"$ciql" watch "$iq"

step "evaluate both policies on the same 10 held-out episodes"
p_ciql_a=$("$ciql" job "$ciql_a" --json | grep -o '"policy_id":[0-9]*' | cut -d: -f2)
p_iq=$("$ciql" job "$iq" --json | grep -o '"policy_id":[0-9]*' | cut -d: -f2)
for p in "$p_ciql_a" "$p_iq"; do
  "$ciql" eval "$p" --episodes 10 --seed 2000000 | tee -a "$out/comparison.txt"
done
"$ciql" policies | tee -a "$out/comparison.txt"

step "the rewards each recovered: return against length over the mix (the paper's alignment figure)"
"$ciql" reward "$p_ciql_a" --dataset "$mix" --plot "$out/plots/alignment_ciql-a.png" | tail -n 2
"$ciql" reward "$p_iq" --dataset "$mix" --plot "$out/plots/alignment_iq-learn.png" | tail -n 2

step "ask CIQL-A's policy for an action: the first state of the first Better demonstration"
"$ciqld" demos inspect --demos "$out/demos/better_10.obs.hdf5" --demo 0 --step 0 > "$out/observation.json"
observation=$(sed -n 's/.*"observation":\[\([^]]*\)\].*/\1/p' "$out/observation.json")
"$ciql" act "$p_ciql_a" --obs "$observation"
echo "(the demonstrator did: $(sed -n 's/.*"action":\[\([^]]*\)\].*/\1/p' "$out/observation.json"))"

step "watch both policies: one video of each on the first held-out episode, its first 200 steps (rendered by ciqld, MuJoCo offscreen on EGL), replays of a Better, a Worse and a Failed demonstration with their confidence, and the learning curves of both jobs"
"$ciql" eval "$p_ciql_a" --episodes 1 --seed 2000000 --horizon 200 --video "$out/videos/ciql-a" --camera frontview --camera sideview
"$ciql" eval "$p_iq" --episodes 1 --seed 2000000 --horizon 200 --video "$out/videos/iq-learn" --camera frontview --camera sideview
"$ciql" datasets show "$mix" --video "$out/videos/replays" --trajectories 0,10,20 > /dev/null
for name in ciql-a iq-learn; do
  "$ciqld" frame --video "$out/videos/$name/episode-000.mp4" --at -1 --out "$out/videos/$name/last-frame.png"
done
"$ciql" job "$ciql_a" --plot "$out/plots/curves_ciql-a.png"
"$ciql" job "$iq" --plot "$out/plots/curves_iq-learn.png"
"$ciql" jobs --plot "$out/plots/curves_both.png"

kill -TERM "$server"
wait "$server"
trap - EXIT
step "done in $(( $(date +%s) - started )) s; ciqld stopped cleanly. Outputs are in ${out#"$root"/}:"
echo "  comparison.txt  the two policies side by side"
echo "  plots/          confidence_histogram.png, confidence_trajectories.png, alignment_ciql-a.png, alignment_iq-learn.png,"
echo "                  curves_ciql-a.png, curves_iq-learn.png, curves_both.png (learning curves)"
echo "  videos/         ciql-a/ and iq-learn/: episode-000.mp4 (front and side views) and its last-frame.png;"
echo "                  replays/: trajectories 0, 10, 20 of the mix (Better, Worse, Failed) with their confidence"
echo "  demos/          the generated robosuite HDF5 files"
echo "  data/ciql.db    the SQLite database (datasets, jobs, events, policies); data/jobs/ the checkpoints"
echo "  ciqld.log       the server's log"
