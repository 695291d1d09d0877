#!/usr/bin/env bash
# `make test`, the Python half: builds and installs the SDK from this tree into .deps/python
# (its stubs generated from proto/), type-checks its public API with mypy --strict, and runs
# its tests against a real ciqld (target/debug/ciqld, built first by `make test`).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
py="$root/.deps/python/bin/python"
[ -x "$py" ] || { echo "test_python: .deps/python is missing: run make deps" >&2; exit 1; }
"$py" -m pip install --quiet --no-deps --no-build-isolation --force-reinstall "$root/python"
rm -rf "$root/python/build" "$root/python/src/ciql.egg-info"
(cd "$root/python" && "$py" -m mypy --strict -p ciql --config-file pyproject.toml)
export CIQLD="${CIQLD:-$root/target/debug/ciqld}"
# Each test file on its own process group; robosuite's numba caches land in the venv.
(cd "$root/python" && "$py" -m pytest -q -p no:cacheprovider tests "$@")
