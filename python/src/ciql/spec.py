"""What a policy's environment expects: the observation's named slices (with frame, unit and
robosuite key), the action's numbers and their scale, the control rate, the conventions of
the robosuite version it follows. The same description ciqld's ``Envs`` service gives."""

from __future__ import annotations

from dataclasses import dataclass

from .v1 import envs_pb2 as epb


@dataclass(frozen=True)
class Slice:
    name: str
    start: int
    stop: int
    meaning: str
    frame: str
    unit: str
    robosuite_key: str

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class ActionNumber:
    name: str
    meaning: str
    frame: str
    unit: str
    scale: float
    low: float
    high: float


@dataclass(frozen=True)
class Spec:
    env: str
    observation_size: int
    action_size: int
    observation: tuple[Slice, ...]
    action: tuple[ActionNumber, ...]
    control_hz: float
    horizon: int
    robosuite_version: str
    conventions: tuple[str, ...]
    controller: str

    @staticmethod
    def from_pb(m: epb.EnvSpec) -> Spec:
        return Spec(
            env=m.id,
            observation_size=m.observation_size,
            action_size=m.action_size,
            observation=tuple(
                Slice(s.name, s.start, s.start + s.len, s.meaning, s.frame, s.unit, s.robosuite_key)
                for s in m.observation
            ),
            action=tuple(
                ActionNumber(a.name, a.meaning, a.frame, a.unit, a.scale, a.low, a.high)
                for a in m.action
            ),
            control_hz=m.control_hz,
            horizon=m.horizon,
            robosuite_version=m.robosuite_version,
            conventions=tuple(m.conventions),
            controller=m.controller,
        )

    def slice(self, name: str) -> slice:
        """The index range of a named slice, e.g. ``obs[spec.slice("cube_pos")]``."""
        for s in self.observation:
            if s.name == name:
                return slice(s.start, s.stop)
        known = ", ".join(s.name for s in self.observation)
        raise KeyError(f"{name}: no such slice in {self.env}; known: {known}")

    def __str__(self) -> str:
        rows = [f"{self.env}: {self.observation_size} observation numbers, {self.action_size} "
                f"action numbers in [-1, 1] at {self.control_hz:g} Hz "
                f"(robosuite {self.robosuite_version} conventions)"]
        rows += [f"  obs {s.start}:{s.stop} {s.name} ({s.frame}, {s.unit}): {s.meaning}"
                 for s in self.observation]
        rows += [f"  act {i} {a.name}: {a.meaning} (+1: {a.scale:g} {a.unit})"
                 for i, a in enumerate(self.action)]
        return "\n".join(rows)
