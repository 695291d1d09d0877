"""A real ciqld on a free loopback port for the SDK's tests: the binary `make test` builds
(target/debug/ciqld, or $CIQLD), a fresh data folder, a bearer token."""

from __future__ import annotations

import os
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

import ciql

ROOT = Path(__file__).resolve().parents[2]
HUMAN = Path(os.environ.get("CIQL_HUMAN_DEMOS", ROOT.parent / "shared" / "data" / "robosuite-lift-iiwa-human"))
TOKEN = "sdk-test-token"

# A job that trains in seconds (the Rust tests' quick settings).
QUICK = dict(
    batch=32,
    hidden=[64, 64],
    warmup_steps=200,
    screen_every=0,
    test_episodes=2,
    test_seeds=1,
    test_horizon=40,
    train_horizon=100,
    report_every=50,
)


def human_file(name: str) -> Path:
    path = HUMAN / name
    if not path.exists():
        pytest.fail(f"{path} is missing: these tests need the shared human demonstrations (../shared/data)")
    return path


@dataclass
class Server:
    addr: str
    process: subprocess.Popen[str]
    data_dir: Path


def start_server(data_dir: Path, *extra: str) -> Server:
    binary = Path(os.environ.get("CIQLD", ROOT / "target" / "debug" / "ciqld"))
    if not binary.exists():
        pytest.fail(f"{binary} is missing: build it first (cargo build --bins; `make test` does)")
    process = subprocess.Popen(
        [str(binary), "serve", "--addr", "127.0.0.1:0", "--data-dir", str(data_dir), *extra],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "CIQL_LOG": "warn", "NO_COLOR": "1"},
    )
    assert process.stdout is not None
    first = process.stdout.readline().strip()
    prefix = "ciqld: listening on "
    if not first.startswith(prefix):
        process.kill()
        pytest.fail(f"ciqld did not start: first line {first!r}")
    # Keep draining stdout so ciqld never blocks on a full pipe.
    threading.Thread(target=lambda: [None for _ in process.stdout or []], daemon=True).start()
    return Server(first[len(prefix):], process, data_dir)


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = start_server(tmp_path_factory.mktemp("ciqld"), "--token", TOKEN, "--max-concurrent-jobs", "1")
    yield s
    s.process.terminate()
    s.process.wait(timeout=30)


@pytest.fixture(scope="session")
def client(server: Server) -> Iterator[ciql.Client]:
    with ciql.connect(server.addr, token=TOKEN) as c:
        yield c


@pytest.fixture(scope="session")
def trained(client: ciql.Client) -> int:
    """The policy of a short CIQL-A job on the human Better(30) data, watched to its end."""
    dataset = client.datasets.upload(human_file("better_30.obs.hdf5")).dataset
    (job,) = client.jobs.create("ciql-a", [dataset.id], seeds=[0], name="sdk-quick", updates=200, **QUICK)
    ended = client.jobs.wait(job.id)
    assert ended.state == ciql.v1.jobs_pb2.JOB_STATE_SUCCEEDED, ended.message
    return ended.policy_id
