"""Training rollouts on Ray (``--backend ray``): the same data as local rollouts, worker errors
as WorkerError, a tiny training run, and an address that does not answer as a quick one-line error.
One local Ray instance (2 CPUs) serves the module."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import twin
from agents import checkpoint
from agents.ray_cluster import RayUnavailable, cluster_address, probe, start_ray
from agents.vec import VecEnv, WorkerError
from bordertwin.cli import main
from twin.env import EnvUsageError

ray = pytest.importorskip("ray")

# 3 drones, 5-step episodes on a small map. Small, too, so that the env's float32 matrix products (coverage
# grid, twin/env.py) stay below OpenBLAS's threading size: the inline VecEnv here (BLAS on every core) then does
# the same arithmetic as the actors (one BLAS thread each, as Ray and VecEnv's worker processes set).
SMALL = {"map.length_m": 800.0, "map.depth_m": 600.0, "map.entry_points": [], "map.no_fly": [], "map.obstacles": []}


def small_scenario():
    return twin.apply_overrides(twin.load_scenario("normal"), n_drones=3, max_steps=5, **SMALL)


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    started = start_ray(None, num_cpus=2)
    yield
    if started:
        ray.shutdown()


def _refused_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed on exit: nothing listens there


def _assert_same(a, b) -> None:
    for name, x, y in zip(getattr(a, "_fields", range(len(a))), a, b, strict=True):
        if name == "infos":
            np.testing.assert_equal(x, y)  # dicts of numbers, NaN where a metric is undefined
        else:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=str(name))


def test_ray_rollouts_are_the_local_rollouts_bit_for_bit():
    from agents.ray_vec import RayVecEnv

    sc, rng = small_scenario(), np.random.default_rng(0)
    local, remote = VecEnv(sc, 3, seed=11), RayVecEnv(sc, 3, seed=11, workers=2)  # slices of 2 and 1 copies
    try:
        assert remote.slices == [(0, 2), (2, 3)]
        for k in ("n_envs", "n_agents", "agent_names", "obs_dim", "state_dim", "n_actions", "discrete"):
            assert getattr(remote, k) == getattr(local, k), k
        _assert_same(local.reset(), remote.reset())
        ends = 0
        for _ in range(12):  # 5-step episodes: every copy auto-resets twice
            act = rng.uniform(-1.2, 1.2, (3, 3, 5)).astype(np.float32)
            a, b = local.step(act), remote.step(act)
            _assert_same(a, b)
            ends += sum("episode" in i for i in b.infos)
        assert ends == 6
        bad = np.zeros((3, 3, 5), np.float32)
        bad[2, 1, 0] = np.nan
        with pytest.raises(EnvUsageError, match="in env copy 2"):
            remote.step(bad)  # refused before any actor moved: the next steps still match
        act = rng.uniform(-1, 1, (3, 3, 5)).astype(np.float32)
        _assert_same(local.step(act), remote.step(act))
    finally:
        local.close()
        remote.close()
    assert ray.is_initialized(), "close() leaves a Ray it did not start running"


def test_a_failing_ray_worker_raises_worker_error_with_its_traceback():
    from agents.ray_vec import RayVecEnv

    with pytest.raises(WorkerError, match=r"(?s)worker 0 \(env copies 0\.\.0\) raised:.*Traceback.*no-such-scenario"):
        RayVecEnv("no-such-scenario", 1, seed=0, workers=1)
    vec = RayVecEnv(small_scenario(), 2, seed=0, workers=1)
    try:
        vec.reset()
        bad = np.zeros((2, 3, 2), np.float32)
        with pytest.raises(WorkerError, match=r"(?s)worker 0 \(env copies 0\.\.1\) raised:.*Traceback.*shape"):
            vec._gather([vec.actors[0].call.remote("step", bad)])  # past the batch check: the actor's VecEnv raises
        ray.kill(vec.actors[0])
        t0 = time.perf_counter()
        with pytest.raises(WorkerError, match="worker 0 .* died"):
            vec.step(np.zeros((2, 3, 5), np.float32))
        assert time.perf_counter() - t0 < 30
    finally:
        vec.close()


def _train_args(out, *extra) -> list[str]:
    args = ["train", "--algo", "mappo", "--scenario", "normal", "--drones", "3", "--episode-steps", "10",
            "--steps", "120", "--envs", "2", "--no-progress", "--out", str(out), "--rollout-steps", "20",
            "--minibatch-size", "60", "--update-epochs", "1", "--eval-every", "0", "--no-record", *extra]
    for kv in SMALL_SET:
        args += ["--set", kv]
    return args


SMALL_SET = ("map.length_m=800.0", "map.depth_m=600.0", "map.entry_points=[]", "map.no_fly=[]", "map.obstacles=[]")


def _cli(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bordertwin.cli", *args], env=env, capture_output=True, text=True,
                          timeout=180)


@pytest.mark.slow
def test_train_on_a_ray_cluster_writes_its_run_and_learns_what_a_local_run_learns(tmp_path):
    gcs = ray.get_runtime_context().gcs_address  # this module's Ray, as a cluster another driver joins
    probe(gcs)  # a real head passes the probe
    proc = _cli(*_train_args(tmp_path / "ray", "--backend", "ray", "--workers", "2", "--ray-address", gcs))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert main(_train_args(tmp_path / "local", "--no-subprocess")) == 0
    for out in ("ray", "local"):
        assert (tmp_path / out / "policy.pt").is_file() and (tmp_path / out / "checkpoints" / "last.pt").is_file()
    saved = [checkpoint.load(tmp_path / out / "checkpoints" / "last.pt") for out in ("ray", "local")]
    assert saved[0]["config"]["backend"] == "ray" and saved[0]["config"]["ray_address"] == gcs
    for k, v in saved[1]["models"]["actor"].items():
        assert torch.equal(saved[0]["models"]["actor"][k], v), k  # same data, same seed: the same weights
    assert ray.is_initialized(), "the other driver's shutdown left the cluster up"


def test_train_refuses_more_ray_workers_than_env_copies(tmp_path, capsys):
    assert main(_train_args(tmp_path / "x", "--backend", "ray", "--workers", "3")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "workers" in err[0] and "n_envs" in err[0], err
    assert not (tmp_path / "x").exists()


def test_an_address_that_does_not_answer_is_a_quick_one_line_error(tmp_path, monkeypatch):
    port = _refused_port()
    t0 = time.perf_counter()
    with pytest.raises(RayUnavailable, match=f"127.0.0.1:{port}.*does not answer"):
        probe(f"127.0.0.1:{port}")
    assert time.perf_counter() - t0 < 2
    with socket.socket() as s:  # a port that accepts connections, with no Ray behind it
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(RayUnavailable, match="accepts connections but no Ray GCS replies"):
            probe(f"127.0.0.1:{s.getsockname()[1]}", timeout_s=1)
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")
    assert cluster_address(None) == "10.0.0.1:6379" and cluster_address("ray://h:1") == "ray://h:1"
    monkeypatch.setenv("RAY_ADDRESS", "")
    assert cluster_address(None) is None and cluster_address("local") is None

    env = {**os.environ, "RAY_ADDRESS": f"127.0.0.1:{port}"}  # as Ray reads it, no --ray-address
    t0 = time.perf_counter()
    proc = _cli(*_train_args(tmp_path / "bad", "--backend", "ray"), env=env)
    took = time.perf_counter() - t0
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1 and "does not answer" in err[0], proc.stderr
    assert err[0].startswith("bordertwin train: error: Ray at")
    assert not (tmp_path / "bad").exists(), "nothing is written before Ray answers"
    assert took < 60, took
