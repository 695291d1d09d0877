#!/usr/bin/env bash
# `make fuzz`: runs each cargo-fuzz target of server/fuzz for SECONDS, then prints one line
# per target with its executions and whether it crashed. Usage: scripts/fuzz.sh SECONDS TARGET...
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
seconds=$1
shift
if ! cargo +nightly --version >/dev/null 2>&1; then
  echo "fuzz: the nightly toolchain is needed (rustup toolchain install nightly)" >&2
  exit 1
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
  cargo install cargo-fuzz --locked --version 0.13.2
fi
root=$PWD
corpus=$root/target/fuzz-corpus
# The human demonstrations that seed the HDF5 target, where the Makefile's HUMAN_DEMOS finds them.
shared=${CIQL_HUMAN_DEMOS:-}
# The fuzz binaries get no rpath (server/build.rs gives one to ciqld only).
export LD_LIBRARY_PATH="$root/.deps/libtorch/lib:$root/.deps/mujoco/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export CIQL_ASSETS="$root/.deps/robosuite/assets"
cd server/fuzz
# One build for every target; ASan (cargo fuzz's default) on the Rust code.
cargo +nightly fuzz build --release
summary=()
failed=0
for target in "$@"; do
  mkdir -p "$corpus/$target"
  seeds=(seeds/"$target")
  extra=()
  if [[ $target == hdf5_file ]]; then
    # Real files: 4 to 9 MB each, so inputs may be that large.
    extra=(-max_len=10000000)
    [[ -d $shared ]] && seeds+=("$shared")
  fi
  log=$root/target/fuzz-$target.log
  status=ok
  if ! cargo +nightly fuzz run --release "$target" "$corpus/$target" "${seeds[@]}" -- -max_total_time="$seconds" -timeout=30 -rss_limit_mb=4096 "${extra[@]}" >"$log" 2>&1; then
    status="CRASHED (see $log and server/fuzz/artifacts/$target/)"
    failed=1
  fi
  runs=$(grep -Eo 'Done [0-9]+ runs' "$log" | tail -1 | grep -Eo '[0-9]+' || echo "?")
  summary+=("fuzz $target: $runs executions in ${seconds} s, $status")
done
printf '%s\n' "${summary[@]}"
exit $failed
