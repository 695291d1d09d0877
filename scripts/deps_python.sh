#!/usr/bin/env bash
# `make deps`, the Python half: a virtual environment in .deps/python holding exactly the
# pinned, hash-checked packages of python/requirements-dev.txt (the SDK's runtime, its
# build, pytest and mypy, Gymnasium, robosuite 1.5.2 with MuJoCo 3.3.7), installed with
# --no-deps so nothing unlisted comes in. The SDK itself is (re)installed into it by
# scripts/test_python.sh, since it is built from the working tree's proto/ and python/.
# Idempotent: a stamp names the lock, this script and the interpreter.
set -euo pipefail

if [ "${CIQL_DEPS:-all}" = build ]; then
  echo "deps: CIQL_DEPS=build: the SDK's test environment (.deps/python) is not made"
  exit 0
fi
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.deps/python"
lock="$root/python/requirements-dev.txt"
python=${PYTHON:-python3}

if ! "$python" -c 'import sys, venv, ensurepip; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
  echo "deps: the SDK's tests need Python >= 3.10 with venv and ensurepip ($python: $("$python" --version 2>&1)); apt-get install python3-venv" >&2
  exit 1
fi
want=$(cat "${BASH_SOURCE[0]}" "$lock" | sha256sum | cut -d' ' -f1)-$("$python" -c 'import sys; print(sys.version.split()[0])')
if [ -f "$venv/.stamp" ] && [ "$(cat "$venv/.stamp")" = "$want" ] && [ -x "$venv/bin/python" ]; then
  echo "deps: up to date in .deps/python (the SDK's test environment); nothing downloaded"
  exit 0
fi

# The environment takes 1.4 GiB (robosuite's 0.5 GiB of meshes and demonstrations among it),
# and pip unpacks each wheel beside it first; nothing is kept in pip's cache.
# shellcheck source=scripts/disk.sh
. "$root/scripts/disk.sh"
mkdir -p "$root/.deps"
need_free_mib "$root/.deps" 2200 "the SDK's test environment (.deps/python)" || exit 1
echo "deps: creating .deps/python (SDK tests: grpcio, pytest, mypy, Gymnasium, robosuite 1.5.2)"
rm -rf "$venv"
"$python" -m venv "$venv"
if ! "$venv/bin/python" -m pip install --quiet --no-cache-dir --no-deps --require-hashes --only-binary=:all: -r "$lock"; then
  echo "deps: installing python/requirements-dev.txt failed (see pip's message above); PyPI must be reachable" >&2
  exit 1
fi
echo "$want" > "$venv/.stamp"
du -sh "$venv" | awk '{print "deps: done, .deps/python holds " $1}'
