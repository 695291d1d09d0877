"""`connect(addr, token=None, ca_cert=None)` and the client: one attribute per service of
ciql.v1 (envs, datasets, jobs, sweeps, policies), each method one RPC. Messages come back
as the generated, typed protobuf classes of :mod:`ciql.v1`."""

from __future__ import annotations

import builtins
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import numpy.typing as npt

from . import errors
from ._rpc import Rpc, channel
from .policy import RemotePolicy
from .spec import Spec
from .v1 import (
    datasets_pb2 as dpb,
    datasets_pb2_grpc as dgrpc,
    envs_pb2 as epb,
    envs_pb2_grpc as egrpc,
    jobs_pb2 as jpb,
    jobs_pb2_grpc as jgrpc,
    policies_pb2 as ppb,
    policies_pb2_grpc as pgrpc,
    sweeps_pb2 as spb,
    sweeps_pb2_grpc as sgrpc,
    system_pb2 as sypb,
    system_pb2_grpc as sygrpc,
)

# Bytes of an HDF5 file per upload message (ciqld accepts up to its --max-message-bytes).
_CHUNK = 1 << 20

JOB_STATES = {
    "queued": jpb.JOB_STATE_QUEUED,
    "running": jpb.JOB_STATE_RUNNING,
    "succeeded": jpb.JOB_STATE_SUCCEEDED,
    "failed": jpb.JOB_STATE_FAILED,
    "cancelled": jpb.JOB_STATE_CANCELLED,
}
_FINAL = {jpb.JOB_STATE_SUCCEEDED, jpb.JOB_STATE_FAILED, jpb.JOB_STATE_CANCELLED}


def connect(
    addr: str = "127.0.0.1:50051",
    token: str | None = None,
    ca_cert: str | Path | None = None,
    timeout_s: float | None = 60.0,
) -> Client:
    """A client of the ciqld at ``addr`` (``host:port``, ``http://`` or ``https://``).
    ``token``: ciqld's bearer token, sent on every call; ``ca_cert``: a PEM file to trust for
    TLS (e.g. ciqld's self-signed certificate); ``timeout_s``: the deadline of each unary
    call (streams, uploads, evaluations and reward recovery over a dataset have none). Fails with :class:`ciql.errors.Unavailable` when nothing
    answers within 10 s."""
    chan = channel(addr, ca_cert)
    try:
        grpc.channel_ready_future(chan).result(timeout=10)
    except grpc.FutureTimeoutError:
        chan.close()
        raise errors.Unavailable(f"no ciqld answered at {addr} within 10 s") from None
    return Client(Rpc(chan, token, timeout_s))


def _settings(settings: dict[str, Any]) -> jpb.TrainSettings:
    fields = jpb.TrainSettings.DESCRIPTOR.fields_by_name
    for key in settings:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise TypeError(f"{key}: not a training setting; known: {known}")
    return jpb.TrainSettings(**settings)


def _confidence(confidence: dict[str, Any] | None) -> dpb.ConfidenceParams | None:
    return None if confidence is None else dpb.ConfidenceParams(**confidence)


class Client:
    """ciqld's services. Close it (or use it as a context manager) to release the channel."""

    def __init__(self, rpc: Rpc) -> None:
        self._rpc = rpc
        self.envs = Envs(rpc)
        self.datasets = Datasets(rpc)
        self.jobs = Jobs(rpc)
        self.sweeps = Sweeps(rpc)
        self.policies = Policies(rpc)

    def info(self) -> sypb.ServerInfo:
        """ciqld's version, its libtorch and MuJoCo, its devices, its schema."""
        return self._rpc.unary(sygrpc.SystemStub(self._rpc.channel).GetInfo, sypb.GetInfoRequest())

    def policy(self, policy_id: int, checkpoint: str = "best", sample: bool = False) -> RemotePolicy:
        """The served policy ``policy_id`` at ``checkpoint`` ("best", "last"): a callable
        from observations to actions, with its environment's spec."""
        policy = self.policies.get(policy_id)
        spec = Spec.from_pb(self.envs.get(policy.env))
        return RemotePolicy(self._rpc, policy, spec, checkpoint, sample)

    def close(self) -> None:
        self._rpc.channel.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Envs:
    def __init__(self, rpc: Rpc) -> None:
        self._rpc, self._stub = rpc, egrpc.EnvsStub(rpc.channel)

    def list(self) -> list[epb.EnvSpec]:
        return list(self._rpc.unary(self._stub.List, epb.ListEnvsRequest()).envs)

    def get(self, env_id: str) -> epb.EnvSpec:
        return self._rpc.unary(self._stub.Get, epb.GetEnvRequest(id=env_id))


class Datasets:
    def __init__(self, rpc: Rpc) -> None:
        self._rpc, self._stub = rpc, dgrpc.DatasetsStub(rpc.channel)

    def upload(
        self,
        path: str | Path,
        name: str | None = None,
        env: str = "iiwa-lift-v1",
        description: str = "",
    ) -> dpb.UploadResponse:
        """Uploads a robosuite or robomimic HDF5 file (detected from its content), in 1 MiB
        chunks. ``name`` defaults to the file's stem. The same content again answers the
        stored dataset with ``existing`` set."""
        path = Path(path)
        header = dpb.UploadHeader(
            name=name or path.name.split(".")[0],
            env=env,
            format=dpb.DATASET_FORMAT_HDF5,
            description=description,
        )

        def messages() -> Iterator[dpb.UploadRequest]:
            yield dpb.UploadRequest(header=header)
            with path.open("rb") as f:
                while chunk := f.read(_CHUNK):
                    yield dpb.UploadRequest(chunk=chunk)

        return self._rpc.unary(self._stub.Upload, messages(), deadline=False)

    def upload_trajectories(
        self,
        name: str,
        trajectories: Iterable[dict[str, Any]],
        env: str = "iiwa-lift-v1",
        description: str = "",
    ) -> dpb.UploadResponse:
        """Uploads trajectories as arrays: each a dict with ``observations`` (T + 1 x
        observation size), ``actions`` (T x action size), and optionally ``rewards`` (T),
        ``labels`` (T booleans) and ``name``."""
        header = dpb.UploadHeader(
            name=name, env=env, format=dpb.DATASET_FORMAT_TRAJECTORIES, description=description
        )

        def messages() -> Iterator[dpb.UploadRequest]:
            yield dpb.UploadRequest(header=header)
            for i, t in enumerate(trajectories):
                yield dpb.UploadRequest(
                    trajectory=dpb.Trajectory(
                        name=str(t.get("name", f"trajectory-{i}")),
                        observations=np.asarray(t["observations"], np.float64).ravel().tolist(),
                        actions=np.asarray(t["actions"], np.float64).ravel().tolist(),
                        rewards=np.asarray(t.get("rewards", []), np.float64).ravel().tolist(),
                        labels=[bool(b) for b in t.get("labels", [])],
                    )
                )

        return self._rpc.unary(self._stub.Upload, messages(), deadline=False)

    def list(self, env: str = "") -> list[dpb.Dataset]:
        return list(self._rpc.unary(self._stub.List, dpb.ListDatasetsRequest(env=env)).datasets)

    def get(self, dataset_id: int = 0, name: str = "") -> dpb.Dataset:
        return self._rpc.unary(self._stub.Get, dpb.GetDatasetRequest(id=dataset_id, name=name))

    def delete(self, dataset_id: int) -> dpb.DeleteDatasetResponse:
        return self._rpc.unary(self._stub.Delete, dpb.DeleteDatasetRequest(id=dataset_id))

    def combine(
        self, name: str, dataset_ids: Sequence[int], total: int = 0, seed: int | None = None
    ) -> dpb.Dataset:
        request = dpb.CombineRequest(name=name, dataset_ids=list(dataset_ids), total=total)
        if seed is not None:
            request.seed = seed
        return self._rpc.unary(self._stub.Combine, request)

    def score(
        self, dataset_id: int, include_weights: bool = False, **confidence: Any
    ) -> tuple[dpb.ScoreSummary, builtins.list[dpb.TrajectoryWeights]]:
        """The confidence of every transition (keywords: ``theta_n_deg``, ``mu``, ``epsilon``,
        ``actuator_rule``, ``actuator_weight``, ``actuator_radius``): the summary, and with
        ``include_weights`` each trajectory's weights."""
        request = dpb.ScoreRequest(
            dataset_id=dataset_id,
            params=dpb.ConfidenceParams(**confidence),
            include_weights=include_weights,
        )
        summary: dpb.ScoreSummary | None = None
        weights: builtins.list[dpb.TrajectoryWeights] = []
        for m in self._rpc.stream(self._stub.Score, request):
            if m.HasField("summary"):
                summary = m.summary
            else:
                weights.append(m.weights)
        if summary is None:
            raise errors.DataLoss("Score ended without its summary")
        return summary, weights


class Jobs:
    def __init__(self, rpc: Rpc) -> None:
        self._rpc, self._stub = rpc, jgrpc.JobsStub(rpc.channel)

    def create(
        self,
        algorithm: str,
        datasets: Sequence[int],
        seeds: Sequence[int] = (0,),
        name: str = "",
        env: str = "",
        device: str = "",
        confidence: dict[str, Any] | None = None,
        **settings: Any,
    ) -> list[jpb.Job]:
        """One job per seed. ``settings`` are TrainSettings' fields by name (``preset``,
        ``updates``, ``batch``, ``hidden``, ``critic_lr``, ``screen_every``, ...); a name
        that is not one raises TypeError before any call."""
        request = jpb.CreateJobRequest(
            name=name,
            algorithm=algorithm,
            dataset_ids=list(datasets),
            env=env,
            settings=_settings(settings),
            confidence=_confidence(confidence),
            seeds=list(seeds),
            device=device,
        )
        return list(self._rpc.unary(self._stub.Create, request).jobs)

    def get(self, job_id: int) -> jpb.Job:
        return self._rpc.unary(self._stub.Get, jpb.GetJobRequest(id=job_id))

    def list(
        self, states: Sequence[str] = (), algorithm: str = "", dataset_id: int = 0, limit: int = 0
    ) -> list[jpb.Job]:
        request = jpb.ListJobsRequest(
            states=[JOB_STATES[s] for s in states],
            algorithm=algorithm,
            dataset_id=dataset_id,
            limit=limit,
        )
        return list(self._rpc.unary(self._stub.List, request).jobs)

    def watch(self, job_id: int, after_seq: int = 0, reconnect_s: float = 30.0) -> Iterator[jpb.JobEvent]:
        """The job's events in order from ``after_seq`` (a snapshot first), until it ends.
        A stream that breaks (ciqld restarting, the network) is resumed after the last event
        seen, for up to ``reconnect_s`` seconds of trying, so no event is lost or repeated."""
        last = after_seq
        while True:
            try:
                for event in self._rpc.stream(
                    self._stub.Watch, jpb.WatchJobRequest(id=job_id, after_seq=last)
                ):
                    if event.seq > 0:
                        last = event.seq
                    yield event
                    if event.HasField("finished"):
                        return
                if self.get(job_id).state in _FINAL:
                    return
            except errors.Unavailable:
                deadline = time.monotonic() + reconnect_s
                while True:
                    time.sleep(0.5)
                    try:
                        self.get(job_id)
                        break
                    except errors.Unavailable:
                        if time.monotonic() > deadline:
                            raise

    def wait(self, job_id: int) -> jpb.Job:
        """Follows the job to its end and returns it as it ended."""
        for _ in self.watch(job_id):
            pass
        return self.get(job_id)

    def cancel(self, job_id: int) -> jpb.Job:
        return self._rpc.unary(self._stub.Cancel, jpb.CancelJobRequest(id=job_id))

    def hold(self, job_id: int) -> jpb.Job:
        return self._rpc.unary(self._stub.Hold, jpb.HoldJobRequest(id=job_id))

    def release(self, job_id: int) -> jpb.Job:
        return self._rpc.unary(self._stub.Release, jpb.ReleaseJobRequest(id=job_id))


class Sweeps:
    def __init__(self, rpc: Rpc) -> None:
        self._rpc, self._stub = rpc, sgrpc.SweepsStub(rpc.channel)

    def create(
        self,
        name: str,
        algorithms: Sequence[str],
        datasets: Sequence[int],
        seeds: Sequence[int] = (0,),
        theta_n_deg: Sequence[float] = (),
        env: str = "",
        device: str = "",
        confidence: dict[str, Any] | None = None,
        **settings: Any,
    ) -> spb.Sweep:
        """A grid of jobs: algorithms x datasets x noise angles x seeds, with the same
        keyword settings as :meth:`Jobs.create`."""
        request = spb.CreateSweepRequest(
            name=name,
            algorithms=list(algorithms),
            dataset_ids=list(datasets),
            theta_n_deg=list(theta_n_deg),
            seeds=list(seeds),
            settings=_settings(settings),
            confidence=_confidence(confidence),
            env=env,
            device=device,
        )
        return self._rpc.unary(self._stub.Create, request)

    def get(self, sweep_id: int) -> spb.Sweep:
        return self._rpc.unary(self._stub.Get, spb.GetSweepRequest(id=sweep_id))

    def list(self) -> list[spb.Sweep]:
        return list(self._rpc.unary(self._stub.List, spb.ListSweepsRequest()).sweeps)

    def watch(self, sweep_id: int) -> Iterator[spb.Sweep]:
        """The sweep each time one of its jobs moves, until every job has ended."""
        return self._rpc.stream(self._stub.Watch, spb.GetSweepRequest(id=sweep_id))

    def cancel(self, sweep_id: int) -> spb.Sweep:
        return self._rpc.unary(self._stub.Cancel, spb.GetSweepRequest(id=sweep_id))

    def hold(self, sweep_id: int) -> spb.Sweep:
        return self._rpc.unary(self._stub.Hold, spb.GetSweepRequest(id=sweep_id))

    def release(self, sweep_id: int) -> spb.Sweep:
        return self._rpc.unary(self._stub.Release, spb.GetSweepRequest(id=sweep_id))

    def report(self, sweep_ids: Sequence[int]) -> spb.SweepReport:
        """Table I of the sweeps (success by dataset and by noise angle, with intervals)."""
        return self._rpc.unary(self._stub.Report, spb.ReportSweepsRequest(ids=list(sweep_ids)))


class Policies:
    def __init__(self, rpc: Rpc) -> None:
        self._rpc, self._stub = rpc, pgrpc.PoliciesStub(rpc.channel)

    def list(self, job_id: int = 0, env: str = "") -> list[ppb.Policy]:
        request = ppb.ListPoliciesRequest(job_id=job_id, env=env)
        return list(self._rpc.unary(self._stub.List, request).policies)

    def get(self, policy_id: int) -> ppb.Policy:
        return self._rpc.unary(self._stub.Get, ppb.GetPolicyRequest(id=policy_id))

    def act(
        self,
        policy_id: int,
        observations: Sequence[float] | npt.NDArray[Any],
        checkpoint: str = "best",
        sample: bool = False,
    ) -> ppb.ActResponse:
        """One Act call as the API has it: B x observation size numbers, row-major, in;
        B x action size out. No check here: ciqld's own refusals come back as raised.
        :meth:`Client.policy` gives the numpy form with shapes checked."""
        request = ppb.ActRequest(
            policy_id=policy_id,
            checkpoint=checkpoint,
            observations=np.asarray(observations, np.float32).ravel().tolist(),
            sample=sample,
        )
        return self._rpc.unary(self._stub.Act, request)

    def evaluate(
        self,
        policy_id: int,
        episodes: int = 10,
        seed: int | None = None,
        horizon: int = 0,
        checkpoint: str = "best",
    ) -> ppb.EvaluateResponse:
        """Grasp and lift success in ciqld's simulation, deterministic actions, episodes
        ``seed``, ``seed + 1``, ... (default seed: the screening episodes')."""
        request = ppb.EvaluateRequest(
            policy_id=policy_id, checkpoint=checkpoint, episodes=episodes, horizon=horizon
        )
        if seed is not None:
            request.seed = seed
        return self._rpc.unary(self._stub.Evaluate, request, deadline=False)

    def reward(
        self,
        policy_id: int,
        observations: npt.ArrayLike,
        actions: npt.ArrayLike,
        next_observations: npt.ArrayLike,
        checkpoint: str = "best",
    ) -> npt.NDArray[np.float64]:
        """The recovered reward r = Q(s, a) - gamma V(s') of each transition."""
        transitions = ppb.Transitions(
            observations=np.asarray(observations, np.float32).ravel().tolist(),
            actions=np.asarray(actions, np.float32).ravel().tolist(),
            next_observations=np.asarray(next_observations, np.float32).ravel().tolist(),
        )
        request = ppb.RecoverRewardRequest(
            policy_id=policy_id, checkpoint=checkpoint, transitions=transitions
        )
        return np.asarray(self._rpc.unary(self._stub.RecoverReward, request).rewards)

    def dataset_returns(
        self, policy_id: int, dataset_id: int, checkpoint: str = "best"
    ) -> ppb.RecoverRewardResponse:
        """Each trajectory's discounted recovered return, with the return-length correlation."""
        request = ppb.RecoverRewardRequest(
            policy_id=policy_id, checkpoint=checkpoint, dataset_id=dataset_id
        )
        return self._rpc.unary(self._stub.RecoverReward, request, deadline=False)

    def export(
        self,
        policy_id: int,
        out_dir: str | Path,
        format: str = "onnx",
        reward: bool = False,
        checkpoint: str = "best",
    ) -> Path:
        """Writes the checkpoint as files that run without ciqld into the new folder
        ``out_dir`` (refused where it exists): actor.onnx, actor_sampled.onnx, with
        ``reward`` critic.onnx, the weights as safetensors, policy.json. The files arrive
        into ``out_dir.partial``, each checked against its sha256, and the folder is renamed
        into place when whole. Load it with :func:`ciql.exported.load`."""
        import hashlib
        import shutil

        out = Path(out_dir)
        if out.exists():
            raise FileExistsError(f"out_dir: {out} exists; export writes a new folder")
        partial = out.with_name(out.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        request = ppb.ExportPolicyRequest(policy_id=policy_id, checkpoint=checkpoint, format=format, reward=reward)
        try:
            partial.mkdir(parents=True)
            name, data = "", bytearray()
            for chunk in self._rpc.stream(self._stub.Export, request):
                if not chunk.name or "/" in chunk.name or chunk.name.startswith("."):
                    raise errors.DataLoss(f"ciqld sent a file named {chunk.name!r}")
                if chunk.name != name and data:
                    raise errors.DataLoss(f"{name} ended without its last chunk")
                name = chunk.name
                data += chunk.data
                if chunk.last:
                    if hashlib.sha256(data).hexdigest() != chunk.sha256 or len(data) != chunk.bytes:
                        raise errors.DataLoss(f"{name} arrived altered")
                    (partial / name).write_bytes(bytes(data))
                    name, data = "", bytearray()
            if data:
                raise errors.DataLoss(f"{name} ended without its last chunk")
            partial.rename(out)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        return out

    def render(
        self,
        policy_id: int,
        out_dir: str | Path,
        episodes: int = 1,
        seed: int | None = None,
        horizon: int = 0,
        cameras: Sequence[str] = (),
        checkpoint: str = "best",
    ) -> builtins.list[Path]:
        """Videos (MP4) of episodes, written into ``out_dir``; each file is written under a
        temporary name and renamed when whole, so a broken call leaves no partial video."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        request = ppb.RenderPolicyRequest(
            policy_id=policy_id,
            checkpoint=checkpoint,
            episodes=episodes,
            horizon=horizon,
        )
        request.video.cameras.extend(cameras)
        if seed is not None:
            request.seed = seed
        written: builtins.list[Path] = []
        part: Path | None = None
        f = None
        try:
            for chunk in self._rpc.stream(self._stub.Render, request):
                if f is None:
                    part = out / f".{chunk.name}.part"
                    f = part.open("wb")
                f.write(chunk.data)
                if chunk.HasField("summary"):
                    f.close()
                    f = None
                    assert part is not None
                    final = out / chunk.name
                    part.replace(final)
                    written.append(final)
        finally:
            if f is not None:
                f.close()
                assert part is not None
                part.unlink(missing_ok=True)
        return written
