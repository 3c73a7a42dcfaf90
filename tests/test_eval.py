"""bordertwin eval: grid, outputs, statistics, resume, interruption, bad input, backends."""

import csv
import json
import math

import numpy as np
import pytest
from scipy import stats

import bordertwin.evaluation.harness as harness
from bordertwin.cli import main
from bordertwin.commands.eval import parse_seeds, parse_sweeps
from bordertwin.evaluation import EvalSpec, groups_of, run_grid
from bordertwin.evaluation.report import mean_ci, paired_p, scenario_labels, write_report

TINY = ["--scenarios", "normal", "--drones", "3", "--steps", "30", "--no-progress"]


def cli(*args):
    return main(["eval", *args])


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_seeds_are_a_count_or_a_list():
    assert parse_seeds("3") == [0, 1, 2]
    assert parse_seeds("7,19,23") == [7, 19, 23]
    assert parse_seeds("7,") == [7]


def test_sweeps_combine_as_a_product():
    s = parse_sweeps(["reward.w_coverage=0.5,1", "policy.flight.patrol_agl_m=60,90"])
    assert len(s) == 4 and s[0] == [("reward.w_coverage", 0.5), ("policy.flight.patrol_agl_m", 60)]


def test_ci_and_paired_test_by_hand():
    m, h = mean_ci(np.array([1.0, 2.0, 3.0, 4.0]))
    assert m == 2.5 and h == pytest.approx(3.182446 * np.std([1, 2, 3, 4], ddof=1) / 2, rel=1e-5)
    a = [{"scenario": "normal", "seed": s, "x": v} for s, v in enumerate([1.0, 2.0, 3.0])]
    b = [{"scenario": "normal", "seed": s, "x": v} for s, v in enumerate([2.0, 2.5, 4.5])]
    p, n = paired_p(a, b, "x")
    assert n == 3 and p == pytest.approx(0.0742, abs=1e-3)  # diffs 1, .5, 1.5: t = 3.46 on 2 dof


def test_report_pools_the_scenarios_paired_by_scenario_and_seed(tmp_path):
    cov = {("m0", "idleness"): [80.0, 81.0], ("m0", "marl"): [82.0, 82.5],
           ("m1", "idleness"): [60.0, 62.0], ("m1", "marl"): [61.5, 62.5]}
    recs = [{"policy": pol, "scenario": sc, "scenario_name": sc, "seed": seed, "n_drones": 20, "sweep": "",
             "coverage_pct": v} for (sc, pol), vals in cov.items() for seed, v in enumerate(vals)]
    text = write_report(tmp_path / "report.md", recs, "cmd", len(recs))
    pooled = text.split("## 2 scenarios pooled, 20 drones")[1].split("##")[0]
    assert "idleness 4, marl 4" in pooled
    assert "| marl | **72.1 ± " in pooled  # (82 + 82.5 + 61.5 + 62.5) / 4
    diffs = [2.0, 1.5, 1.5, 0.5]  # marl - idleness per (scenario, seed): paired over all four
    assert paired_p(recs[2:4] + recs[6:8], recs[0:2] + recs[4:6], "coverage_pct") == pytest.approx(
        (stats.ttest_1samp(diffs, 0).pvalue, 4))
    single = write_report(tmp_path / "one.md", [r for r in recs if r["scenario"] == "m0"], "cmd", 4)
    assert "pooled" not in single


def test_not_significant_lists_one_line_per_pair_of_policies(tmp_path):
    vals = {"idleness": ([80.0, 82.0, 81.0], [40.0, 41.0, 39.0]), "marl": ([81.0, 80.0, 80.5], [40.5, 40.0, 40.2])}
    recs = [{"policy": pol, "scenario": "m0", "scenario_name": "m0", "seed": seed, "n_drones": 20, "sweep": "",
             "coverage_pct": cov[seed], "energy_wh_per_drone": wh[seed]}
            for pol, (cov, wh) in vals.items() for seed in range(3)]
    text = write_report(tmp_path / "report.md", recs, "cmd", len(recs))
    lines = [ln for ln in text.split("## Not significant")[1].split("##")[0].splitlines() if ln.startswith("- ")]
    assert len(lines) == 1, lines  # idleness is best on both columns, neither difference significant
    p_cov, _ = paired_p(recs[:3], recs[3:], "coverage_pct")
    assert lines[0].startswith("- m0, 20 drones: idleness is not significantly better than marl (paired t-tests) on ")
    assert f"Coverage (%) (p = {p_cov:.2f}, n = 3)" in lines[0] and "; Energy (Wh/drone) (p = " in lines[0]


def test_grid_outputs_and_pairing(tmp_path):
    out = tmp_path / "ev"
    assert cli("--policies", "random,rule", "--seeds", "2", "--jobs", "1", "--out", str(out), *TINY) == 0
    rows = read_csv(out / "results.csv")
    assert [(r["policy"], r["seed"]) for r in rows] == [("random", "0"), ("rule", "0"), ("random", "1"), ("rule", "1")]
    for col in ("coverage_pct", "detection_accuracy_pct", "false_alarms_per_h", "energy_wh_per_drone",
                "crossing_detect_weakest_pct", "resilience_coverage_pct", "n_drones", "steps_flown",
                "coverage_bound_pct", "detection_censored_pct", "detection_ceiling_pct", "censored_intrusions"):
        assert col in rows[0]
    assert all(r["n_drones"] == "3" and r["steps_flown"] == "30.0" for r in rows)
    assert all(r["coverage_bound_pct"] == "100.0" and r["scenario_name"] == "normal" for r in rows)  # 3 x 2.1 km^2
    recs = json.loads((out / "results.json").read_text())
    assert len(recs) == 4 and len(recs[0]["coverage_curve_pct"]) == 3  # one point per 10 s
    report = (out / "report.md").read_text()
    assert "bordertwin eval --policies random,rule" in report.splitlines()[3]
    assert "Student t" in report and "paired t-test" in report
    assert ("| Policy | Coverage (%) | Coverage bound (%) | Energy (Wh/drone) | Detection accuracy (%) "
            "| False alarms (/h) |") in report
    assert "| Detection, late unseen apart (%) | Strict detection ceiling (%) |" in report
    cov = [float(r["coverage_pct"]) for r in rows if r["policy"] == "rule"]
    mean, half = mean_ci(np.array(cov))
    assert f"{mean:.1f} ± {half:.1f}" in report
    for png in ("coverage_over_time", "scalability", "resilience", "detection_vs_altitude"):
        assert (out / "plots" / f"{png}.png").stat().st_size > 1000


def test_coverage_bound_beside_coverage_per_swarm_size(tmp_path):
    """One drone: the bound is below 100 % (42.1 % on normal, docs/metrics.md), shown without a CI in the
    column beside coverage; the episode's coverage stays under it."""
    out = tmp_path / "ev"
    assert cli("--policies", "idleness", "--seeds", "2", "--jobs", "1", "--out", str(out), "--scenarios", "normal",
               "--drones", "1", "--steps", "30", "--no-progress") == 0
    rows = read_csv(out / "results.csv")
    assert all(float(r["coverage_bound_pct"]) == pytest.approx(42.054, abs=1e-3) for r in rows)
    assert all(float(r["coverage_pct"]) < float(r["coverage_bound_pct"]) for r in rows)
    row = next(line for line in (out / "report.md").read_text().splitlines() if line.startswith("| idleness |"))
    assert row.split(" | ")[2] == "42.1"


def test_scenario_file_is_labelled_by_its_name(tmp_path):
    path = tmp_path / "sectors" / "east.toml"
    path.parent.mkdir()
    path.write_text('extends = "normal"\nname = "east_sector"\n')
    out = tmp_path / "ev"
    assert cli("--policies", "rule", "--seeds", "1", "--jobs", "1", "--out", str(out), "--scenarios", str(path),
               "--drones", "3", "--steps", "10", "--no-progress") == 0
    rec = json.loads((out / "results.json").read_text())[0]
    assert rec["scenario"] == str(path) and rec["scenario_name"] == "east_sector"  # the key stays the path
    report = (out / "report.md").read_text()
    assert "## east_sector, 3 drones" in report
    assert not any(line.startswith("#") and "east.toml" in line for line in report.splitlines())


def test_scenario_labels_keep_two_files_of_one_name_apart():
    recs = [{"scenario": "normal", "scenario_name": "normal"},
            {"scenario": "a/east.toml", "scenario_name": "sector"},
            {"scenario": "b/west.toml", "scenario_name": "sector"},
            {"scenario": "c/x.toml", "scenario_name": "twin"}, {"scenario": "d/x.toml", "scenario_name": "twin"},
            {"scenario": "old/file.toml"}, {"scenario": "a/east.toml", "scenario_name": "sector"}]
    assert scenario_labels(recs) == {"normal": "normal", "a/east.toml": "sector (east)", "b/west.toml": "sector (west)",
                                     "c/x.toml": "twin (c/x.toml)", "d/x.toml": "twin (d/x.toml)",
                                     "old/file.toml": "old/file.toml"}  # a record from before scenario_name


def test_process_pool_matches_inline(tmp_path):
    spec = EvalSpec(policies=["idleness"], scenarios=["normal"], seeds=[0, 1], drones=[3], steps=30)
    inline = run_grid(spec, tmp_path / "a", jobs=1, progress=False)
    pooled = run_grid(spec, tmp_path / "b", jobs=2, progress=False)
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in inline]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in pooled]


def test_batched_worlds_give_the_records_of_single_episodes(tmp_path):
    """--worlds 3: the seeds of one policy fly on one batch of worlds; every record is that of the
    episode flown alone (a sweep's two settings are two env keys, so two batches)."""
    spec = EvalSpec(policies=["idleness", "rule"], scenarios=["normal"], seeds=[0, 1, 2], drones=[4], steps=30,
                    sweeps=[[("wind.mean_speed_mps", 2.0)], [("wind.mean_speed_mps", 6.0)]])
    single = run_grid(spec, tmp_path / "a", jobs=1, progress=False)
    batched = run_grid(spec, tmp_path / "b", jobs=1, progress=False, worlds=3)
    assert len(groups_of(spec.episodes(), 3)) == 4
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in single]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in batched]
    assert len({r["coverage_pct"] for r in single}) > 3  # the seeds and settings differ


def test_resume_runs_only_missing_episodes(tmp_path, monkeypatch):
    out = tmp_path / "ev"
    assert cli("--policies", "rule", "--seeds", "3", "--jobs", "1", "--out", str(out), *TINY) == 0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    (out / "episodes.jsonl").write_text("\n".join(lines[:2]) + "\n")
    assert cli("--policies", "rule", "--seeds", "3", "--jobs", "1", "--out", str(out), *TINY) == 2  # refuses
    ran = []
    real = harness.run_group_safe
    monkeypatch.setattr(harness, "run_group_safe", lambda g, d: ran.extend(k.seed for k in g) or real(g, d))
    assert cli("--policies", "rule", "--seeds", "3", "--jobs", "1", "--out", str(out), "--resume", *TINY) == 0
    assert ran == [2]
    assert len(read_csv(out / "results.csv")) == 3


def test_interrupt_keeps_finished_episodes(tmp_path, monkeypatch):
    out = tmp_path / "ev"
    real = harness.run_group_safe
    calls = []

    def flaky(g, d):
        calls.append(g)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(g, d)

    monkeypatch.setattr(harness, "run_group_safe", flaky)
    assert cli("--policies", "rule", "--seeds", "4", "--jobs", "1", "--worlds", "1", "--out", str(out), *TINY) == 130
    assert len(read_csv(out / "results.csv")) == 2
    assert "2 of 4 planned episodes finished" in (out / "report.md").read_text()


def test_failing_episode_is_reported_not_fatal(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ev"
    real = harness.run_group_safe
    monkeypatch.setattr(harness, "run_group_safe",
                        lambda g, d: [{**r, "error": "RuntimeError: boom"} if r["seed"] == 1 else r
                                          for r in real(g, d)])
    assert cli("--policies", "rule", "--seeds", "3", "--jobs", "1", "--out", str(out), *TINY) == 2
    assert "1 of 3 episodes failed" in capsys.readouterr().err
    assert len(read_csv(out / "results.csv")) == 2
    assert "RuntimeError: boom" in (out / "report.md").read_text()


@pytest.mark.parametrize("args, words", [
    (["--policies", "rule,nonsense"], ["unknown policy 'nonsense'", "idleness"]),
    (["--policies", "rule", "--scenarios", "atlantis"], ["atlantis", "agent_loss"]),
    (["--policies", "missing.pt"], ["missing.pt"]),
    (["--policies", "rule", "--sweep", "wind.no_such_key=1,2"], ["no_such_key"]),
    (["--policies", "random", "--sweep", "policy.flight.patrol_agl_m=60"], ["random", "patrol_agl_m"]),
    (["--policies", "idleness", "--sweep", "policy.border_band_m=0"], ["border_band_m", "> 0"]),
    (["--policies", "idleness", "--sweep", "policy.border_weight=-1"], ["border_weight", ">= 0"]),
    (["--policies", "idleness", "--sweep", "policy.entry_spread_m=0"], ["entry_spread_m", "> 0"]),
    (["--policies", "idleness", "--sweep", "policy.flight.weather_agl=no"], ["weather_agl", "true or false"]),
    (["--policies", "rule", "--seeds", "x"], ["--seeds"]),
    (["--policies", "rule", "--sweep", "wind.mean_speed_mps"], ["--sweep", "KEY=VALUE"]),
    (["--policies", "rule", "--sweep", "=1,2"], ["--sweep", "non-empty KEY"]),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, words):
    out = tmp_path / "ev"
    full = [*TINY, *args] if "--scenarios" not in args else [*args, "--drones", "3", "--no-progress"]
    assert cli(*full, "--out", str(out)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and all(w in err for w in words), err
    assert not out.exists()


def test_sweep_changes_the_world_and_the_policy(tmp_path):
    spec = EvalSpec(policies=["rule"], scenarios=["normal"], seeds=[0], drones=[3], steps=30,
                    sweeps=parse_sweeps(["policy.flight.patrol_agl_m=60,100"]))
    recs = run_grid(spec, tmp_path, jobs=1, progress=False)
    assert [r["sweep"] for r in recs] == ["policy.flight.patrol_agl_m=60", "policy.flight.patrol_agl_m=100"]
    assert recs[1]["agl_mean_m"] > recs[0]["agl_mean_m"] + 20


def test_ray_backend_matches_process_backend(tmp_path):
    pytest.importorskip("ray")
    spec = EvalSpec(policies=["rule"], scenarios=["normal"], seeds=[0, 1], drones=[3], steps=20)
    local = run_grid(spec, tmp_path / "p", jobs=1, progress=False)
    ray_recs = run_grid(spec, tmp_path / "r", jobs=2, backend="ray", progress=False)
    for a, b in zip(local, ray_recs, strict=True):
        assert a["coverage_pct"] == b["coverage_pct"] and a["episode_reward"] == b["episode_reward"]
        assert math.isclose(a["energy_wh_per_drone"], b["energy_wh_per_drone"])


def test_record_writes_one_mcap_per_episode(tmp_path):
    out = tmp_path / "ev"
    assert cli("--policies", "rule", "--seeds", "2", "--jobs", "1", "--out", str(out), "--record", "--steps", "10",
               "--scenarios", "normal", "--drones", "3", "--no-progress") == 0
    names = sorted(p.name for p in (out / "recordings").iterdir())
    assert names == ["rule-normal-n3-s0.mcap", "rule-normal-n3-s1.mcap"]


def test_sigterm_stops_the_pool_workers_too(tmp_path):
    import os
    import subprocess
    import sys
    import time

    def children(pid):
        out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
        return [int(p) for p in out.split()]

    proc = subprocess.Popen([sys.executable, "-m", "bordertwin.cli", "eval", "--policies", "rule", "--seeds", "40",
                             "--jobs", "2", "--out", str(tmp_path / "ev"), "--scenarios", "normal", "--drones", "3",
                             "--steps", "300", "--worlds", "1", "--sweep", "sensor.kind=analytic", "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (tmp_path / "ev" / "episodes.jsonl").exists() and time.time() < deadline:
        time.sleep(0.2)
    workers = children(proc.pid)
    assert workers, "no pool workers seen"
    proc.send_signal(15)
    assert proc.wait(timeout=60) == 130
    time.sleep(1.0)
    alive = [w for w in workers
             if os.path.exists(f"/proc/{w}") and "Z" not in open(f"/proc/{w}/stat").read().split()[2]]
    assert not alive, f"pool workers still running after SIGTERM: {alive}"
    assert len(read_csv(tmp_path / "ev" / "results.csv")) >= 1
