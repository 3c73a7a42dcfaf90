"""The core CLI: scenarios, scenario check, simulate."""

import json

import pytest

from bordertwin.cli import main
from bordertwin.keyvalues import KeyValueError, parse_key_values, parse_value, split_key_value


def test_help_lists_core_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("scenarios", "scenario", "simulate"):
        assert cmd in out


def test_scenarios_lists_builtins_with_descriptions(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = [ln.split()[0] for ln in lines]
    assert names == sorted(["normal", "intrusion_heavy", "agent_loss", "adversarial", "storm", "curriculum"])
    assert all(len(ln.split(None, 1)[1]) > 10 for ln in lines)


def test_scenario_check_ok_and_bad(tmp_path, capsys):
    assert main(["scenario", "check", "storm"]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "normal"\n[wind]\nmean_speed_mps = -4.0\n')
    assert main(["scenario", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "wind.mean_speed_mps" in err and str(bad) in err and len(err.strip().splitlines()) == 1


def test_simulate_json_metrics(capsys, tmp_path):
    assert main(["simulate", "--scenario", "normal", "--policy", "random", "--drones", "4",
                 "--steps", "80", "--seed", "3", "--json", "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_drones"] == 4 and out["seed"] == 3
    m = out["metrics"]
    assert m["steps"] == 80 and m["duration_s"] == 80.0
    assert 0.0 <= m["coverage_pct"] <= 100.0 and m["energy_wh_per_drone"] > 0


def test_simulate_set_overrides_scenario_keys_and_rejects_unknown_ones(capsys):
    args = ["simulate", "--policy", "random", "--steps", "10", "--no-record", "--json"]
    assert main(args + ["--set", "swarm.n_drones=3", "--set", "sensor.kind=analytic"]) == 0
    assert json.loads(capsys.readouterr().out)["n_drones"] == 3
    assert main(args + ["--set", "sensor.kinds=analytic"]) == 2
    assert "unknown key 'sensor.kinds'" in capsys.readouterr().err
    assert main(args + ["--set", "sensor.kind"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err
    assert main(args + ["--set", " =3"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--set" in err and "non-empty KEY" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("text, value", [
    ("3", 3), (" 0.5 ", 0.5), ("1e3", 1000.0), ("-2", -2), ("01", 1), ("true", True), ("False", False),
    ("[1, 2]", [1, 2]), ('{"a": 1}', {"a": 1}), ('"3"', "3"), ("analytic", "analytic"), ("", ""),
    ("a=b", "a=b"),
])
def test_key_value_parser_types_values(text, value):
    got = parse_value(text)
    assert got == value and type(got) is type(value)


def test_key_value_parser_splits_and_rejects_bad_items():
    assert parse_key_values(["sensor.kind=analytic", " n_drones = 8", "x=a=b", "n_drones=9"]) == {
        "sensor.kind": "analytic", "n_drones": 9, "x": "a=b"}
    assert split_key_value("wind.mean_speed_mps=2,6", "--sweep") == ("wind.mean_speed_mps", "2,6")
    for bad in ("sensor.kind", "=3", "  =3"):
        with pytest.raises(KeyValueError, match="--set"):
            parse_key_values([bad], "--set")
    with pytest.raises(KeyValueError, match="nested too deeply"):
        parse_value("[" * 100_000 + "]" * 100_000)


def test_simulate_unknown_policy_exits_2(capsys):
    assert main(["simulate", "--policy", "nosuch", "--steps", "5", "--no-record"]) == 2
    assert "nosuch" in capsys.readouterr().err


def test_scenario_keys_lists_defaults_and_ranges(capsys):
    assert main(["scenario", "keys", "drone"]) == 0
    lines = capsys.readouterr().out.splitlines()
    row = next(ln for ln in lines if ln.startswith("drone.mass_kg "))
    assert "0.915" in row and "[0.05, 50.0]" in row
    assert all(ln.startswith("drone.") for ln in lines)
    assert main(["scenario", "keys", "nosuchtable"]) == 2
