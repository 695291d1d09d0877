"""A served policy as a callable: numpy observations in, numpy actions out, over Act (one
call per observation or batch) or Control (one stream for a fixed-rate loop)."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import grpc
import numpy as np
import numpy.typing as npt

from . import errors
from ._rpc import Rpc
from .spec import Spec
from .v1 import policies_pb2 as ppb, policies_pb2_grpc as pgrpc

FloatArray = npt.NDArray[np.float32]


class RemotePolicy:
    """The policy ``id`` at one checkpoint, served by ciqld. ``spec`` says what its
    observation and action numbers mean; ``policy(obs)`` is ``policy.act(obs)``."""

    def __init__(self, rpc: Rpc, policy: ppb.Policy, spec: Spec, checkpoint: str, sample: bool) -> None:
        self._rpc = rpc
        self._stub = pgrpc.PoliciesStub(rpc.channel)
        self.id: int = policy.id
        self.info: ppb.Policy = policy
        self.spec: Spec = spec
        self.checkpoint = checkpoint
        self.sample = sample

    def _rows(self, obs: npt.ArrayLike) -> tuple[FloatArray, bool]:
        a = np.asarray(obs, dtype=np.float32)
        single = a.ndim == 1
        if single:
            a = a[None, :]
        if a.ndim != 2 or a.shape[1] != self.spec.observation_size or a.shape[0] == 0:
            raise errors.InvalidArgument(
                f"observations: shape {np.shape(obs)} is not ({self.spec.observation_size},) "
                f"or (B, {self.spec.observation_size}) with B >= 1, as {self.spec.env} "
                f"observes (see policy.spec)"
            )
        return a, single

    def act(self, obs: npt.ArrayLike) -> FloatArray:
        """The action for one observation (shape (observation_size,) -> (action_size,)) or
        for each row of a batch ((B, observation_size) -> (B, action_size)); each number in
        [-1, 1]. Non-finite numbers are refused by ciqld (InvalidArgument naming the index)."""
        rows, single = self._rows(obs)
        request = ppb.ActRequest(
            policy_id=self.id,
            checkpoint=self.checkpoint,
            observations=rows.ravel().tolist(),
            sample=self.sample,
        )
        response = self._rpc.unary(self._stub.Act, request)
        actions = np.asarray(response.actions, dtype=np.float32).reshape(-1, self.spec.action_size)
        return actions[0] if single else actions

    __call__ = act

    def control(self, rate_hz: float | None = None) -> Control:
        """A closed loop over one Control stream: ``with policy.control(20) as loop:
        action = loop.step(obs)``. With ``rate_hz``, each ``step`` first waits for its tick
        of a fixed-rate clock (``loop.late`` counts ticks that came too late to wait)."""
        return Control(self, rate_hz)


class Control:
    """One Control stream (see :meth:`RemotePolicy.control`). ``latencies_s`` holds each
    step's round trip, from sending the observation to holding its action."""

    def __init__(self, policy: RemotePolicy, rate_hz: float | None) -> None:
        self._policy = policy
        self._rate_hz = rate_hz
        self._period = None if rate_hz is None else 1.0 / rate_hz
        self._requests: queue.Queue[ppb.ControlRequest | None] = queue.Queue()
        self._responses: Iterator[ppb.ControlResponse] | None = None
        self._call: Any = None
        self._tick = 0
        self._next_at = 0.0
        self._lock = threading.Lock()
        self.latencies_s: list[float] = []
        self.late = 0

    def _messages(self) -> Iterator[ppb.ControlRequest]:
        while (m := self._requests.get()) is not None:
            yield m

    def __enter__(self) -> Control:
        p = self._policy
        self._requests.put(
            ppb.ControlRequest(
                # The rate also tells ciqld which answers were late (its metrics).
                open=ppb.ControlOpen(
                    policy_id=p.id,
                    checkpoint=p.checkpoint,
                    sample=p.sample,
                    rate_hz=self._rate_hz or 0.0,
                )
            )
        )
        self._call = p._stub.Control(self._messages(), metadata=p._rpc.metadata)
        self._responses = iter(self._call)
        self._next_at = time.monotonic()
        return self

    def step(self, obs: npt.ArrayLike) -> FloatArray:
        """The action for one observation (shape (observation_size,))."""
        if self._responses is None:
            raise RuntimeError("Control.step outside `with policy.control() as loop:`")
        rows, single = self._policy._rows(obs)
        if not single:
            raise errors.InvalidArgument(
                f"observation: shape {rows.shape}: Control takes one observation a step"
            )
        if self._period is not None:
            wait = self._next_at - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                self.late += 1 if self._tick > 0 else 0
            self._next_at = max(self._next_at + self._period, time.monotonic() - self._period)
        with self._lock:
            self._tick += 1
            start = time.perf_counter()
            self._requests.put(
                ppb.ControlRequest(
                    observation=ppb.ControlObservation(tick=self._tick, values=rows[0].tolist())
                )
            )
            try:
                response = next(self._responses)
            except StopIteration:
                raise errors.Cancelled("ciqld ended the Control stream") from None
            except grpc.RpcError as e:  # raised by the stream's iterator
                raise errors.from_rpc_error(e) from None
            self.latencies_s.append(time.perf_counter() - start)
        if response.tick != self._tick:
            raise errors.DataLoss(f"Control answered tick {response.tick} for tick {self._tick}")
        return np.asarray(response.action, dtype=np.float32)

    def __exit__(self, *exc: object) -> None:
        self._requests.put(None)
        if self._call is not None:
            self._call.cancel()
        self._responses = None
