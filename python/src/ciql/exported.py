"""A policy exported by ``ciqld export`` (or ``ciql policies export``), run with onnxruntime
on the robot's own computer, without ciqld:

    policy = ciql.exported.load("exported/")    # every file checked against policy.json
    action = policy.act(observation)            # (50,) -> (7,), or (B, 50) -> (B, 7)

Needs ``pip install ciql[onnx]`` (onnxruntime)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from . import errors

F32 = npt.NDArray[np.float32]


def changed_files(folder: str | Path) -> list[str]:
    """The files whose sha256 differs from policy.json's (a missing one counts)."""
    folder = Path(folder)
    meta = json.loads((folder / "policy.json").read_text())
    changed = []
    for name, sha in sorted(meta["files"].items()):
        path = folder / name
        if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != sha:
            changed.append(name)
    return changed


class ExportedPolicy:
    """The exported actor (and critic, where exported with the reward)."""

    def __init__(self, folder: Path, meta: dict[str, Any]) -> None:
        import onnxruntime

        self.folder = folder
        self.meta = meta
        env = meta["env"]
        self.observation_size: int = env["observation_size"]
        self.action_size: int = env["action_size"]
        options = onnxruntime.SessionOptions()
        options.log_severity_level = 3
        providers = ["CPUExecutionProvider"]
        self._actor = onnxruntime.InferenceSession(str(folder / "actor.onnx"), options, providers=providers)
        critic = folder / "critic.onnx"
        self._critic = (
            onnxruntime.InferenceSession(str(critic), options, providers=providers) if critic.exists() else None
        )

    def _rows(self, x: npt.ArrayLike, width: int, what: str) -> tuple[F32, bool]:
        a = np.asarray(x, dtype=np.float32)
        single = a.ndim == 1
        a = a[None, :] if single else a
        if a.ndim != 2 or a.shape[1] != width:
            raise errors.InvalidArgument(f"{what}: shape {np.shape(x)} is not ({width},) or (B, {width})")
        return a, single

    def act(self, obs: npt.ArrayLike) -> F32:
        """The deterministic action tanh(mu(s)) in [-1, 1], as ciqld's Act answers it."""
        rows, single = self._rows(obs, self.observation_size, "observation")
        out: F32 = self._actor.run(["action"], {"observation": rows})[0]
        return out[0] if single else out

    __call__ = act

    def q(self, obs: npt.ArrayLike, action: npt.ArrayLike) -> F32:
        """Q(s, a) of the critic, [B] (exported with the reward only)."""
        if self._critic is None:
            raise errors.FailedPrecondition(f"{self.folder} holds no critic: export it with the reward")
        o, _ = self._rows(obs, self.observation_size, "observation")
        a, _ = self._rows(action, self.action_size, "action")
        out: F32 = self._critic.run(["q"], {"observation": o, "action": a})[0][:, 0]
        return out


def load(folder: str | Path) -> ExportedPolicy:
    """Loads an exported policy, refusing it (DataLoss, naming the files) where a file
    differs from the sha256 policy.json recorded for it."""
    folder = Path(folder)
    changed = changed_files(folder)
    if changed:
        raise errors.DataLoss(f"{folder}: {', '.join(changed)} differ from the sha256 in policy.json")
    meta = json.loads((folder / "policy.json").read_text())
    if meta.get("format") != "onnx":
        raise errors.FailedPrecondition(f"{folder} holds {meta.get('format')} weights, not ONNX graphs")
    return ExportedPolicy(folder, meta)
