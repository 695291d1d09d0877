"""The SDK against a real ciqld: upload, a job watched to its end, act on one and on a batch
of observations, a Control loop, and every error as its exception with ciqld's message."""

from __future__ import annotations

import math

import numpy as np
import pytest

import ciql
from ciql import errors
from ciql.v1 import jobs_pb2

from conftest import QUICK, TOKEN, Server, human_file


def observations(policy: ciql.RemotePolicy, n: int, seed: int = 0) -> np.ndarray:
    """n observations around a real one (the first of the human data), inside the bounds."""
    rng = np.random.default_rng(seed)
    base = np.zeros(policy.spec.observation_size, np.float32)
    base[policy.spec.slice("cube_pos")] = [0.0, 0.0, 0.82]
    return base + rng.normal(0, 0.05, (n, policy.spec.observation_size)).astype(np.float32)


def test_upload_is_stored_once_and_listed(client: ciql.Client) -> None:
    path = human_file("better_30.obs.hdf5")
    first = client.datasets.upload(path, name="better-again")
    again = client.datasets.upload(path, name="better-again-2")
    assert again.existing and again.dataset.id == first.dataset.id
    assert first.dataset.trajectories == 30 and first.dataset.observation_size == 50
    assert any(d.id == first.dataset.id for d in client.datasets.list())
    summary, weights = client.datasets.score(first.dataset.id, include_weights=True, theta_n_deg=60)
    assert summary.transitions == first.dataset.transitions and len(weights) == 30


def test_a_job_is_watched_in_order_to_its_end(client: ciql.Client, trained: int) -> None:
    policy = client.policies.get(trained)
    events = list(client.jobs.watch(policy.job_id))
    seqs = [e.seq for e in events if e.seq > 0]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "events numbered without a gap"
    kinds = [e.WhichOneof("body") for e in events]
    assert kinds[0] == "snapshot" and "progress" in kinds and kinds[-1] == "finished"
    # Resuming after a seen event repeats nothing.
    tail = list(client.jobs.watch(policy.job_id, after_seq=seqs[-2]))
    assert [e.seq for e in tail if e.seq > 0] == seqs[-1:]
    job = client.jobs.get(policy.job_id)
    assert job.state == jobs_pb2.JOB_STATE_SUCCEEDED and job.step == 200
    assert job in client.jobs.list(states=["succeeded"])


def test_act_on_one_and_on_a_batch(client: ciql.Client, trained: int) -> None:
    policy = client.policy(trained)
    assert policy.spec.observation_size == 50 and policy.spec.action_size == 7
    obs = observations(policy, 64)
    one = policy.act(obs[0])
    batch = policy(obs)
    assert one.shape == (7,) and batch.shape == (64, 7) and batch.dtype == np.float32
    assert np.all(np.abs(batch) <= 1.0) and np.all(np.isfinite(batch))
    # A batch's rows go through other matmul kernels than one row: equal to float rounding.
    np.testing.assert_allclose(one, batch[0], atol=1e-6)
    raw = client.policies.act(trained, obs.ravel())
    np.testing.assert_array_equal(np.asarray(raw.actions, np.float32).reshape(64, 7), batch)
    last = client.policy(trained, checkpoint="last")
    assert last.act(obs).shape == (64, 7)


def test_control_for_100_ticks(client: ciql.Client, trained: int) -> None:
    policy = client.policy(trained)
    obs = observations(policy, 100, seed=1)
    expected = policy.act(obs)
    with policy.control(rate_hz=200) as loop:
        actions = np.stack([loop.step(o) for o in obs])
    np.testing.assert_allclose(actions, expected, atol=1e-6)
    assert len(loop.latencies_s) == 100 and all(0 < t < 1 for t in loop.latencies_s)
    assert loop.late < 100


def test_errors_raise_their_class_with_ciqlds_message(server: Server, client: ciql.Client, trained: int) -> None:
    with ciql.connect(server.addr, token="wrong") as bad:
        with pytest.raises(errors.Unauthenticated) as e:
            bad.datasets.list()
        assert "token" in e.value.message
    with ciql.connect(server.addr) as none:
        with pytest.raises(errors.Unauthenticated):
            none.policies.list()
    with pytest.raises(errors.NotFound) as nf:
        client.policy(987654)
    assert "policy 987654" in nf.value.message and isinstance(nf.value, LookupError)
    with pytest.raises(errors.InvalidArgument) as width:
        client.policies.act(trained, np.zeros(49, np.float32))
    assert "observations" in width.value.message and "50" in width.value.message
    policy = client.policy(trained)
    with pytest.raises(errors.InvalidArgument) as shape:
        policy.act(np.zeros((2, 49)))
    assert "(B, 50)" in shape.value.message
    bad_obs = np.zeros(50, np.float32)
    bad_obs[7] = math.nan
    with pytest.raises(errors.InvalidArgument) as nan:
        policy.act(bad_obs)
    assert "observations[7]" in nan.value.message
    with pytest.raises(errors.NotFound) as env:
        client.envs.get("iiwa-lift-v9")
    assert "iiwa-lift-v1" in env.value.message
    with pytest.raises(TypeError, match="updatez: not a training setting"):
        client.jobs.create("ciql-a", [1], updatez=10)
    with pytest.raises(errors.InvalidArgument) as alg:
        client.jobs.create("ciql-z", [1], updates=10, **QUICK)
    assert "algorithm" in alg.value.message
    assert str(alg.value).startswith("INVALID_ARGUMENT: ")


def test_the_spec_names_every_number(client: ciql.Client) -> None:
    specs = {s.id: ciql.Spec.from_pb(s) for s in client.envs.list()}
    lift = specs["iiwa-lift-v1"]
    assert [s.name for s in lift.observation][:3] == ["cube_pos", "cube_quat", "gripper_to_cube_pos"]
    assert lift.slice("eef_pos") == slice(31, 34)
    assert lift.observation[-1].stop == lift.observation_size == 50
    assert lift.action[0].scale == 0.05 and lift.action[6].name == "grip"
    assert lift.control_hz == 20 and lift.robosuite_version == "1.2.0"
    assert any("gripper_to_cube_pos" in c for c in lift.conventions)
    assert "eef_pos" in str(lift)


def test_uploaded_arrays_become_a_dataset(client: ciql.Client) -> None:
    rng = np.random.default_rng(3)
    trajectories = [
        {"observations": rng.normal(0, 0.1, (11, 50)), "actions": rng.uniform(-1, 1, (10, 7)), "name": f"t{i}"}
        for i in range(3)
    ]
    stored = client.datasets.upload_trajectories("arrays", trajectories)
    assert stored.dataset.trajectories == 3 and stored.dataset.transitions == 30
    assert client.datasets.get(name="arrays").id == stored.dataset.id


def test_calls_as_long_as_their_work_have_no_deadline(server: Server, trained: int) -> None:
    # A 50 ms deadline for ordinary calls; an evaluation takes longer and must not inherit it.
    with ciql.connect(server.addr, token=TOKEN, timeout_s=0.05) as hurried:
        result = hurried.policies.evaluate(trained, episodes=3, horizon=100)
        assert result.evaluation.episodes == 3 and result.seconds > 0.05
