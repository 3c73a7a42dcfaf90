"""Hostile weights, checkpoints and arguments for train / eval / detector: a one-line error (exit 2) naming
the file and what is wrong, before anything runs or is written; shipped weights carry checked digests."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import twin
from agents import checkpoint, marl_policy
from agents.episode import run_episode
from agents.marl_policy import GaussianActor, load_checkpoint
from agents.policy import PolicyError
from bordertwin.cli import main
from twin import detector, digests
from twin.camera import Camera
from twin.detector import CNNDetector, DetectorWeightsError

EVAL = ["--scenarios", "normal", "--drones", "3", "--steps", "20", "--no-progress", "--jobs", "1"]
TINY_TRAIN = ["--algo", "mappo", "--scenario", "normal", "--drones", "3", "--episode-steps", "20", "--steps", "60",
              "--no-subprocess", "--envs", "1", "--no-progress", "--no-record", "--rollout-steps", "20",
              "--minibatch-size", "60", "--eval-every", "0", "--checkpoint-every", "60"]
for _kv in ("map.length_m=800.0", "map.entry_points=[]", "map.no_fly=[]", "map.obstacles=[]"):
    TINY_TRAIN += ["--set", _kv]
ROOT = os.geteuid() == 0


def one_line_error(capsys, *names: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for n in names:
        assert n in err[0], (n, err[0])
    assert "Traceback" not in err[0]
    return err[0]


def snapshot(folder: Path) -> dict:
    """Every file under ``folder`` with its bytes' digest: to assert that a refusal wrote nothing."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory) -> Path:
    """A valid policy file (fresh, untrained actor) for the default observation size: what the variants damage."""
    path = tmp_path_factory.mktemp("pol") / "policy.pt"
    obs_dim = twin.make_env("normal", n_drones=3, max_steps=20).obs_dim
    torch.manual_seed(0)
    checkpoint.save_policy(path, algo="mappo", config={"hidden": 16}, spec={"obs_dim": obs_dim, "action": "box5"},
                           actor=GaussianActor(obs_dim, 5, 16), extra={})
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    assert main(["train", *TINY_TRAIN, "--out", str(out)]) == 0
    return out


def test_shipped_weight_folders_have_manifests_that_match():
    for pt in (marl_policy.shipped_path(), detector.default_weights_path()):
        listed = digests.read_manifest(pt.parent)
        files = sorted(p.name for p in pt.parent.iterdir() if p.suffix == ".pt")
        assert sorted(listed) == files, f"{pt.parent}/SHA256SUMS lists {sorted(listed)}, the folder has {files}"
        for name, digest in listed.items():
            assert digests.sha256_file(pt.parent / name) == digest, name


def _flip(path: Path) -> None:
    b = bytearray(path.read_bytes())
    for i in range(len(b) // 3, len(b) // 3 + 64):
        b[i] ^= 0xFF
    path.write_bytes(bytes(b))


def test_changed_shipped_policy_is_refused_by_its_digest(tmp_path, monkeypatch):
    copy = tmp_path / "weights"
    shutil.copytree(marl_policy.shipped_path().parent, copy)
    monkeypatch.setattr(marl_policy, "shipped_path", lambda: copy / marl_policy.SHIPPED)
    marl_policy.load_shipped()  # the copy with its manifest loads
    _flip(copy / marl_policy.SHIPPED)  # still loads with torch (no CRC check): only the digest tells
    torch.load(copy / marl_policy.SHIPPED, weights_only=True)
    with pytest.raises(PolicyError, match=r"marl_mappo.pt: sha256 .* does not match .*SHA256SUMS"):
        marl_policy.load_shipped()
    (copy / "SHA256SUMS").write_text("")
    with pytest.raises(PolicyError, match="not listed in"):
        marl_policy.load_shipped()


def test_changed_shipped_detector_weights_are_refused_by_their_digest(tmp_path, monkeypatch):
    sc = twin.load_scenario("normal")
    camera = Camera(sc.sensor, sc.map)
    copy = tmp_path / "weights"
    shutil.copytree(detector.default_weights_path().parent, copy)
    monkeypatch.setattr(detector, "default_weights_path", lambda: copy / detector.DEFAULT_WEIGHTS)
    CNNDetector(camera)
    _flip(copy / detector.DEFAULT_WEIGHTS)
    with pytest.raises(DetectorWeightsError, match=r"detector_cnn.pt: sha256 .* does not match"):
        CNNDetector(camera)


def _variant(src: Path, dst: Path, edit) -> Path:
    data = torch.load(src, weights_only=True)
    edit(data)
    torch.save(data, dst)
    return dst


def _nan_actor(d):
    d["models"]["actor"] = {k: torch.full_like(v, float("nan")) for k, v in d["models"]["actor"].items()}


def _inf_one(d):
    d["models"]["actor"]["mean.0.weight"][0, 0] = float("inf")


POLICY_VARIANTS = {
    "nan": (_nan_actor, "holds NaN or infinite values"),
    "inf": (_inf_one, "tensor models.actor.mean.0.weight holds NaN"),
    "no_config": (lambda d: d.pop("config"), "entry 'config' is missing"),
    "no_spec": (lambda d: d.pop("spec"), "entry 'spec' is missing"),
    "no_models": (lambda d: d.pop("models"), "entry 'models' is missing"),
    "no_actor": (lambda d: d["models"].pop("actor"), "no models.actor"),
    "unknown_algo": (lambda d: d.update(algo="sac"), "unknown algorithm 'sac'"),
    "bad_config": (lambda d: d.update(config="{oops"), "entry 'config' is not JSON"),
    "no_hidden": (lambda d: d.update(config="{}"), "config has no 'hidden'"),
    "huge_hidden": (lambda d: d.update(config='{"hidden": 1000000000}'), "hidden=1000000000 (1..4096) out of range"),
    "obs_dim_text": (lambda d: d["spec"].update(obs_dim="abc"), "spec.obs_dim = 'abc' is not an integer"),
    "shape": (lambda d: d["models"]["actor"].update({"mean.0.weight": torch.zeros(3, 3)}),
              "models.actor.mean.0.weight is (3, 3) in the file, this build's GaussianActor expects (16, 126)"),
    "layout": (lambda d: d["models"]["actor"].update({"extra.weight": torch.zeros(2)}), "unexpected: extra.weight"),
}


@pytest.mark.parametrize("case", list(POLICY_VARIANTS))
def test_damaged_policy_file_is_one_line_naming_the_file_and_what(case, policy_file, tmp_path, capsys):
    edit, message = POLICY_VARIANTS[case]
    bad = _variant(policy_file, tmp_path / f"{case}.pt", edit)
    out = tmp_path / "ev"
    assert main(["eval", "--policies", str(bad), "--seeds", "1", "--out", str(out), *EVAL]) == 2
    one_line_error(capsys, str(bad), message)
    assert not out.exists()


@pytest.mark.parametrize("content", [b"", b"hello world\n" * 40, b"PK\x03\x04" + bytes(300), "half"])
def test_truncated_or_garbage_pt_is_one_line_naming_the_file(content, policy_file, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(policy_file.read_bytes()[: policy_file.stat().st_size // 2] if content == "half" else content)
    with pytest.raises(PolicyError, match="bad.pt: not a loadable bordertwin checkpoint"):
        load_checkpoint(bad)
    assert main(["eval", "--policies", str(bad), "--seeds", "1", "--out", str(tmp_path / "ev"), *EVAL]) == 2
    assert "weights_only=False" not in one_line_error(capsys, str(bad), "truncated, damaged or another format")


def test_damaged_policy_in_a_run_folder_is_caught_by_the_folder_manifest(policy_file, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(policy_file.parent, run)
    assert "policy.pt" in digests.read_manifest(run), "save_policy records the digest"
    load_checkpoint(run / "policy.pt")
    _flip(run / "policy.pt")
    with pytest.raises(PolicyError, match="does not match"):
        load_checkpoint(run / "policy.pt")


def test_non_finite_action_at_run_time_names_the_agent_and_the_step(policy_file):
    env = twin.make_env("normal", n_drones=3, max_steps=20)
    policy = load_checkpoint(policy_file, env)
    seen = []

    def poison(obs, actions):  # after the third step the actor's output turns NaN, for every drone
        seen.append(1)
        if len(seen) == 3:
            policy.actor.mean[-1].bias.data[:] = float("nan")

    with pytest.raises(PolicyError, match=r"NaN or infinite action for drone_0 at step 3 \(3 of 3 drones"):
        run_episode(env, policy, seed=0, on_act=poison)


def test_resume_of_a_qmix_checkpoint_of_the_old_mixer_layout_names_both_shapes():
    from agents.qmix import Mixer

    mixer = Mixer(3, 20, 8)
    old = {k: v.clone() for k, v in mixer.state_dict().items()}
    old["w1.2.weight"] = torch.zeros(72, 8)
    with pytest.raises(checkpoint.CheckpointError,
                       match=r"old.pt: models.mixer.w1.2.weight is \(72, 8\) in the file, this build's Mixer "
                             r"expects \(24, 8\)"):
        checkpoint.load_state(mixer, {"mixer": old}, "old.pt", "mixer")
    renamed = {("hyper_" + k if k.startswith("w1") else k): v for k, v in mixer.state_dict().items()}
    with pytest.raises(checkpoint.CheckpointError, match="missing: w1.0.weight, .*unexpected: hyper_w1.0.weight"):
        checkpoint.load_state(mixer, {"mixer": renamed}, "old.pt", "mixer")


def _drop_manifest(d, p):
    (p.parent / "SHA256SUMS").unlink()
    return d


RESUME_VARIANTS = {
    "flipped": (None, "does not match"),
    "truncated": ("truncate", "not a loadable bordertwin checkpoint"),
    "nan_critic": (lambda d: d["models"].update(critic={k: torch.full_like(v, float("nan"))
                                                         for k, v in d["models"]["critic"].items()}),
                   "tensor models.critic.net.0.weight holds NaN"),
    "no_critic": (lambda d: d["models"].pop("critic"), "no models.critic for the Critic"),
    "critic_shape": (lambda d: d["models"]["critic"].update({"net.0.weight": torch.zeros(7, 7)}),
                     "models.critic.net.0.weight is (7, 7) in the file"),
    "no_optim": (lambda d: d.pop("optim"), "no 'optim' entry"),
    "optim_groups": (lambda d: d["optim"]["opt"]["param_groups"][0].update(params=[0, 1]), "optim.opt state"),
    "no_value_norm": (lambda d: d["extra"].pop("value_norm"), "no entry 'value_norm'"),
    "other_algo": (lambda d: d.update(algo="maddpg"), "(maddpg actor)"),
    "no_config": (lambda d: d.pop("config"), "entry 'config' is missing"),
}


@pytest.mark.parametrize("case", list(RESUME_VARIANTS))
def test_damaged_run_checkpoint_refuses_resume_and_writes_nothing(case, run_dir, tmp_path, capsys):
    edit, message = RESUME_VARIANTS[case]
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    last = run / "checkpoints" / "last.pt"
    if edit is None:
        _flip(last)
    else:
        (last.parent / "SHA256SUMS").unlink()  # as if written before digests: the content checks still hold
        if edit == "truncate":
            last.write_bytes(last.read_bytes()[:5000])
        else:
            _variant(last, last, edit)
    before = snapshot(run)
    capsys.readouterr()
    assert main(["train", *TINY_TRAIN, "--out", str(run), "--resume", "--steps", "120"]) == 2
    one_line_error(capsys, str(last), message)
    assert snapshot(run) == before


def test_resume_purges_tensorboard_steps_after_the_restored_one(monkeypatch, tmp_path):
    import types

    import torch.utils.tensorboard as tb

    from agents.scaffold import Scaffold

    opened = {}

    class Writer:
        def __init__(self, logdir, purge_step=None):
            opened.update(logdir=logdir, purge_step=purge_step)

        def close(self):
            pass

    monkeypatch.setattr(tb, "SummaryWriter", Writer)
    exp = types.SimpleNamespace(scenario="normal", seed=0, total_steps=240)
    run = Scaffold(tmp_path, types.SimpleNamespace(name="mappo"), exp, None, None, progress=False)
    run.global_step = 120  # what restore() set
    run.open_logs()
    run.close_logs()
    assert opened["purge_step"] == 120


def test_torn_last_line_of_episodes_is_dropped_and_run_again_on_resume(tmp_path, capsys):
    out = tmp_path / "ev"
    args = ["eval", "--policies", "rule", "--seeds", "2", "--out", str(out), *EVAL]
    assert main(args) == 0
    episodes = out / "episodes.jsonl"
    lines = episodes.read_text().splitlines(keepends=True)
    episodes.write_text(lines[0] + lines[1][: len(lines[1]) // 2])  # the writer killed mid-line
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0
    err = capsys.readouterr().err
    assert "dropped a torn last line" in err and str(episodes) in err
    text = episodes.read_text()
    assert text.endswith("\n") and [json.loads(x)["seed"] for x in text.splitlines()] == [0, 1]
    assert len(json.loads((out / "results.json").read_text())) == 2
    lines = episodes.read_text().splitlines(keepends=True)
    episodes.write_text("{damaged\n" + lines[1])
    before = snapshot(out)
    assert main([*args, "--resume"]) == 2
    one_line_error(capsys, f"{episodes}: line 1 is not an episode record")
    assert snapshot(out) == before
    assert main(args) == 2
    one_line_error(capsys, f"{episodes}: line 1")


def test_results_json_is_strict_json(tmp_path):
    from bordertwin.evaluation.harness import _append, write_results

    rec = {"policy": "rule", "scenario": "normal", "n_drones": 3, "seed": 0, "sweep": "", "steps": 20,
           "coverage_pct": float("nan"), "false_alarms_per_h": float("inf")}
    write_results(tmp_path, [rec])
    _append(tmp_path / "episodes.jsonl", rec)
    for text in ((tmp_path / "results.json").read_text(), (tmp_path / "episodes.jsonl").read_text()):
        assert "NaN" not in text and "Infinity" not in text
    assert json.loads((tmp_path / "results.json").read_text())[0]["coverage_pct"] is None


def test_detector_eval_json_is_strict(capsys):
    assert main(["detector", "eval", "--frames", "2", "--seed", "5", "--json"]) == 0
    text = capsys.readouterr().out

    def refuse(name):
        raise AssertionError(f"bare {name} in --json output")

    json.loads(text, parse_constant=refuse)
    assert "null" in text, "two frames leave some rates undefined: they must be null"


def _detector_variant(tmp_path, name, edit):
    return _variant(detector.default_weights_path(), tmp_path / f"{name}.pt", edit)


DETECTOR_VARIANTS = {
    "nan": (lambda d: d["state_dict"].update({"4.bias": torch.full((32,), float("nan"))}),
            "tensor 4.bias holds NaN or infinite values"),
    "width": (lambda d: d.update(width=8),
              "tensor 0.weight is (16, 2, 3, 3), the width-8 detector CNN it declares expects (8, 2, 3, 3)"),
    "no_width": (lambda d: d.pop("width"), "not detector weights (expected a dict of width, state_dict"),
    "offset": (lambda d: d.update(logit_offset=float("nan")), "logit_offset must be a finite number"),
    "missing_tensor": (lambda d: d["state_dict"].pop("6.bias"), "not the detector CNN's tensors (missing: 6.bias;"),
}


@pytest.mark.parametrize("case", list(DETECTOR_VARIANTS))
def test_damaged_detector_weights_are_a_detector_error_naming_the_file(case, tmp_path):
    edit, message = DETECTOR_VARIANTS[case]
    bad = _detector_variant(tmp_path, case, edit)
    sc = twin.load_scenario("normal")
    with pytest.raises(DetectorWeightsError, match=re.escape(f"{bad}: {message}")):
        CNNDetector(Camera(sc.sensor, sc.map), bad)


@pytest.mark.parametrize("kind", ["policy", "truncated", "garbage"])
def test_sensor_weights_at_another_file_is_one_line(kind, policy_file, tmp_path, capsys):
    path = {"policy": policy_file, "truncated": tmp_path / "t.pt", "garbage": tmp_path / "g.pt"}[kind]
    if kind == "truncated":
        path.write_bytes(detector.default_weights_path().read_bytes()[:3000])
    if kind == "garbage":
        path.write_bytes(b"\x00garbage" * 99)
    message = {"policy": "a MARL policy or training checkpoint (bordertwin-marl/1), not detector weights",
               "truncated": "not loadable detector weights", "garbage": "not loadable detector weights"}[kind]
    assert main(["simulate", "--policy", "rule", "--steps", "2", "--drones", "2", "--no-record", "--json",
                 "--set", f"sensor.weights={path}"]) == 2
    one_line_error(capsys, str(path), message)


def test_detector_train_writes_the_digest_where_a_manifest_is_kept(tmp_path, capsys):
    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "SHA256SUMS").write_text("")
    out = folder / "det.pt"
    assert main(["detector", "train", "--steps", "1", "--batch", "2", "--heldout", "0", "--maps", "0",
                 "--out", str(out)]) == 0
    assert digests.read_manifest(folder) == {"det.pt": digests.sha256_file(out)}
    assert sorted(p.name for p in folder.iterdir()) == ["SHA256SUMS", "det.pt"], "no temporary file left"
    detector.load_weights(out)
    _flip(out)
    with pytest.raises(DetectorWeightsError, match="does not match"):
        detector.load_weights(out)
    capsys.readouterr()
    assert main(["detector", "train", "--steps", "1", "--batch", "2", "--heldout", "0", "--maps", "0",
                 "--out", str(out)]) == 2
    one_line_error(capsys, str(out), "exists (use --force to overwrite)")


@pytest.mark.parametrize("out, message", [
    ("folder", "is a folder, not a file"),
    ("/proc/det.pt", "/proc is not a place for output"),
    ("missing/det.pt", "no such folder"),
])
def test_detector_train_refuses_bad_out_before_training(out, message, tmp_path, capsys):
    (tmp_path / "folder").mkdir()
    target = out if out.startswith("/") else str(tmp_path / out)
    before = snapshot(tmp_path)
    assert main(["detector", "train", "--steps", "1", "--batch", "2", "--heldout", "0", "--maps", "0",
                 "--out", target]) == 2
    one_line_error(capsys, "--out", message)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("argv, names", [
    (["train", *TINY_TRAIN, "--seed", "-1", "--out", "OUT"], "argument --seed: expected an integer in [0, "),
    (["train", *TINY_TRAIN, "--seed", "1.5", "--out", "OUT"], "--seed"),
    (["train", *TINY_TRAIN, "--seed", "abc", "--out", "OUT"], "--seed"),
    (["train", *TINY_TRAIN, "--seed", str(2**64), "--out", "OUT"], "--seed"),
    (["eval", "--policies", "rule", "--seeds=-1,2", "--out", "OUT", *EVAL],
     "--seeds: seeds must be in [0, 4294967295], not -1"),
    (["eval", "--policies", "rule", "--seeds", str(10**25), "--out", "OUT", *EVAL], "--seeds: a count must be in"),
    (["eval", "--policies", "rule", "--seeds", "1.5,2", "--out", "OUT", *EVAL], "--seeds"),
    (["detector", "train", "--steps", "1", "--seed", "-1", "--out", "OUT/w.pt"],
     "argument --seed: expected an integer in [0, "),
    (["detector", "train", "--steps", "1", "--seed", str(2**64), "--out", "OUT/w.pt"], "argument --seed"),
    (["detector", "eval", "--frames", "1", "--seed", str(2**64), "--plot", "OUT/p.png"], "argument --seed"),
    (["detector", "calibrate", "--seed", "x"], "argument --seed"),
])
def test_bad_seeds_are_one_line_errors_and_write_nothing(argv, names, tmp_path, capsys):
    out = tmp_path / "out"
    assert _main_or_exit([a.replace("OUT", str(out)) for a in argv]) == 2
    one_line_error(capsys, names)
    assert not out.exists()


@pytest.mark.parametrize("argv, names", [
    (["train", *TINY_TRAIN, "--hidden", "99999999999", "--out", "OUT"],
     "MAPPOConfig.hidden: expected a number >= 1 and <= 4096"),
    (["train", "--algo", "qmix", "--mixer-embed", "100000", "--out", "OUT"], "QMIXConfig.mixer_embed"),
    (["train", *TINY_TRAIN, "--lr", "abc", "--out", "OUT"], "--lr"),
    (["train", *TINY_TRAIN, "--lr", "nan", "--out", "OUT"], "MAPPOConfig.lr"),
    (["eval", "--policies", "rule", "--seeds", "1", "--sweep", "policy.flight.patrol_agl_m=abc,60", "--out", "OUT",
      *EVAL], "--sweep: policy 'rule' parameter 'flight.patrol_agl_m' is a number (float), not 'abc'"),
])
def test_bad_hyperparameters_are_one_line_errors_naming_the_field(argv, names, tmp_path, capsys):
    out = tmp_path / "out"
    assert _main_or_exit([a.replace("OUT", str(out)) for a in argv]) == 2
    one_line_error(capsys, names)
    assert not out.exists()


def test_experiment_config_refuses_seeds_out_of_range():
    from agents.experiment import SEED_MAX, ConfigError, ExperimentConfig

    ExperimentConfig(seed=SEED_MAX)
    for bad in (-1, SEED_MAX + 1):
        with pytest.raises(ConfigError, match=f"ExperimentConfig.seed: expected a number >= 0 and <= {SEED_MAX}"):
            ExperimentConfig(seed=bad)


def _main_or_exit(argv) -> int:
    """``main``'s status; argparse's own errors exit through SystemExit(2)."""
    try:
        return main(argv)
    except SystemExit as e:
        return int(e.code)


@pytest.mark.parametrize("command", ["train", "eval"])
@pytest.mark.parametrize("where, message", [
    ("afile", "exists and is not a folder"),
    ("afile/sub", "is not a folder"),
    ("/proc/bt", "/proc is not a place for output"),
    ("ro/sub", "is not writable"),
])
def test_out_folder_that_cannot_be_one_is_refused_and_nothing_written(command, where, message, tmp_path, capsys,
                                                                      monkeypatch):
    if ROOT:  # root may write into a mode 555 folder: let the access check see it as a user would
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: real(p, mode) and not str(p).startswith(str(tmp_path / "ro")))
    (tmp_path / "afile").write_text("keep me\n")
    (tmp_path / "ro").mkdir(mode=0o555)
    target = where if where.startswith("/") else str(tmp_path / where)
    before = snapshot(tmp_path)
    argv = ["train", *TINY_TRAIN] if command == "train" else ["eval", "--policies", "rule", "--seeds", "1", *EVAL]
    assert main([*argv, "--out", target]) == 2
    one_line_error(capsys, "--out", message)
    assert snapshot(tmp_path) == before


def test_eval_into_a_closed_pipe_ends_quietly_also_with_a_pool(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "bordertwin.cli", "eval", "--policies", "rule", "--seeds", "2",
                             "--jobs", "2", "--out", str(tmp_path / "ev"), "--scenarios", "normal", "--drones", "2",
                             "--steps", "5", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # `| head` that has read enough
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
