#!/usr/bin/env bash
# `make demo`: the main job end to end on the embedded default (SQLite, local files).
# Starts a release ciqld on a fresh data folder under out/demo, talks to it with ciql, and
# stops it. It grows with the project into the full upload -> score -> train -> evaluate run.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
out="$root/out/demo"
ciqld="$root/target/release/ciqld"
ciql="$root/target/release/ciql"
rm -rf "$out"
mkdir -p "$out"

"$ciqld" serve --addr 127.0.0.1:0 --data-dir "$out/data" > "$out/ciqld.out" 2> "$out/ciqld.log" &
server=$!
trap 'kill "$server" 2>/dev/null || true' EXIT
for _ in $(seq 1 600); do
  grep -q '^ciqld: listening on ' "$out/ciqld.out" 2>/dev/null && break
  kill -0 "$server" 2>/dev/null || { cat "$out/ciqld.log" >&2; echo "demo: ciqld exited early" >&2; exit 1; }
  sleep 0.1
done
addr="http://$(sed -n 's/^ciqld: listening on //p' "$out/ciqld.out")"
export CIQL_ADDR="$addr"
echo "demo: ciqld is listening on $addr (data in ${out#"$root"/}/data)"

echo "demo: ciql health"
"$ciql" health
echo "demo: ciql info"
"$ciql" info

echo "demo: the scripted demonstrator writes Better, Worse and Failed demonstrations (robosuite HDF5)"
for spec in better:10 worse:5 failed:3; do
  "$ciqld" demos generate --quality "${spec%%:*}" --count "${spec##*:}" --out "$out/demos" --json
done
echo "demo: parity of the environment with the Better files (observations from states, open-loop replay)"
"$ciqld" env parity --obs "$out/demos/better_10.obs.hdf5" --sim "$out/demos/better_10.sim.hdf5" --json
echo "demo: environment speed"
"$ciqld" bench env --steps 500 --json

kill -TERM "$server"
wait "$server"
trap - EXIT
echo "demo: ciqld stopped cleanly; outputs are in ${out#"$root"/} (ciqld.log, data/ciql.db, demos/*.hdf5)"
