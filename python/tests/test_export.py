"""An exported policy (ciqld export) run by onnxruntime equals what ciqld's Act answers, its
critic equals the weights it was exported from, and a changed file is refused."""

from __future__ import annotations

import json
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

import ciql
import ciql.exported

from conftest import Server


def ciqld(*args: str) -> subprocess.CompletedProcess[str]:
    import os

    return subprocess.run([os.environ["CIQLD"], *args], capture_output=True, text=True, timeout=300)


def safetensors(path: Path) -> dict[str, np.ndarray]:
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        assert t["dtype"] == "F32"
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(data[8 + n + a : 8 + n + b], np.float32).reshape(t["shape"])
    return out


@pytest.fixture(scope="module")
def exported(server: Server, client: ciql.Client, trained: int, tmp_path_factory: pytest.TempPathFactory) -> Path:
    job = client.policies.get(trained).job_id
    out = tmp_path_factory.mktemp("export") / "policy"
    done = ciqld("export", "--checkpoint", str(server.data_dir / "jobs" / str(job) / "best"), "--reward", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


def test_the_exported_actor_acts_as_act_does(client: ciql.Client, trained: int, exported: Path) -> None:
    local = ciql.exported.load(exported)
    served = client.policy(trained)
    rng = np.random.default_rng(7)
    obs = rng.normal(0, 0.5, (1000, 50)).astype(np.float32)
    assert np.abs(local.act(obs) - served.act(obs)).max() <= 1e-5
    assert local(obs[0]).shape == (7,)
    meta = json.loads((exported / "policy.json").read_text())
    assert meta["env"]["id"] == "iiwa-lift-v1" and meta["onnx_opset"] == 17
    best = next(c for c in client.policies.get(trained).checkpoints if c.kind == "best")
    assert meta["algorithm"] == "ciql-a" and meta["checkpoint_sha256"] == best.sha256


def test_the_exported_critic_is_the_weights_q(exported: Path) -> None:
    local = ciql.exported.load(exported)
    w = safetensors(exported / "critic.safetensors")
    rng = np.random.default_rng(8)
    obs = rng.normal(0, 0.5, (1000, 50)).astype(np.float32)
    act = rng.uniform(-1, 1, (1000, 7)).astype(np.float32)
    h = np.maximum(obs @ w["q1.l0.weight"].T + w["q1.l0.bias"] + act @ w["q1.l0_action"].T, 0)
    layers = sorted({k.split(".")[2] for k in w if k.startswith("q1.rest.")})
    for i, layer in enumerate(layers):
        h = h @ w[f"q1.rest.{layer}.weight"].T + w[f"q1.rest.{layer}.bias"]
        if i + 1 < len(layers):
            h = np.maximum(h, 0)
    q = local.q(obs, act)
    assert q.shape == (1000,)
    assert float(np.max(np.abs(q - h[:, 0]) / np.maximum(np.abs(h[:, 0]), 1e-3))) <= 1e-4


def test_a_changed_file_is_refused_and_bad_exports_write_nothing(server: Server, exported: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in exported.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    data = bytearray((copy / "actor.onnx").read_bytes())
    data[-1] ^= 1
    (copy / "actor.onnx").write_bytes(bytes(data))
    with pytest.raises(ciql.errors.DataLoss, match="actor.onnx differ"):
        ciql.exported.load(copy)
    source = next((server.data_dir / "jobs").iterdir()) / "best"
    exists = ciqld("export", "--checkpoint", str(source), "--out", str(exported))
    assert exists.returncode != 0 and "out: " in exists.stderr
    fmt = ciqld("export", "--checkpoint", str(source), "--format", "tflite", "--out", str(tmp_path / "f"))
    assert fmt.returncode != 0 and "format" in fmt.stderr and not (tmp_path / "f").exists()
    none = ciqld("export", "--checkpoint", str(tmp_path / "absent"), "--out", str(tmp_path / "g"))
    assert none.returncode != 0 and not (tmp_path / "g").exists()


def test_export_over_the_api_writes_the_same_folder(client: ciql.Client, trained: int, exported: Path, tmp_path: Path) -> None:
    out = client.policies.export(trained, tmp_path / "api", reward=True)
    assert sorted(f.name for f in out.iterdir()) == sorted(f.name for f in exported.iterdir())
    for name in ("actor.onnx", "critic.onnx", "actor.safetensors"):
        assert (out / name).read_bytes() == (exported / name).read_bytes()
    meta = json.loads((out / "policy.json").read_text())
    assert meta["provenance"]["policy_id"] == trained and meta["provenance"]["checkpoint"] == "best"
    assert len(meta["provenance"]["dataset_sha256"]) == 1
    assert ciql.exported.load(out).act(np.zeros(50)).shape == (7,)
    with pytest.raises(FileExistsError):
        client.policies.export(trained, out)
    with pytest.raises(ciql.errors.InvalidArgument, match="format"):
        client.policies.export(trained, tmp_path / "bad", format="tflite")
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad.partial").exists()
    with pytest.raises(ciql.errors.NotFound):
        client.policies.export(987654, tmp_path / "none")
    with pytest.raises(ciql.errors.InvalidArgument, match="checkpoint"):
        client.policies.export(trained, tmp_path / "step", checkpoint="12000")
