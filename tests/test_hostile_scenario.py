"""Hostile scenario files and arguments: one line on stderr and exit status 2, nothing written outside --out,
and ``scenario check`` says OK only where ``simulate`` runs."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

import twin
import twin.config
from bordertwin.cli import main
from bordertwin.commands.simulate import recording_paths
from bordertwin.outputs import OutputError
from twin.config import NAME_RE, ScenarioError, builtin_scenarios, estimate_memory_bytes, load_curriculum

TINY = ["--steps", "2", "--drones", "2", "--set", "sensor.kind=analytic"]


def one_line_error(capsys, *needles) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


def files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def test_builtin_scenario_and_stage_names_are_valid_names():
    for name in builtin_scenarios():
        assert NAME_RE.fullmatch(name)
        if name != "curriculum":
            assert NAME_RE.fullmatch(twin.load_scenario(name).name)
    assert all(NAME_RE.fullmatch(s.name) for s in load_curriculum().stages)


@pytest.mark.parametrize("name", ["../../escaped", "/tmp/abs", ".hidden", "a b", "", "x" * 65, "a/b", "tab\t"])
def test_a_name_that_is_no_file_name_is_refused(tmp_path, name):
    f = tmp_path / "named.toml"
    f.write_text(f'extends = "normal"\nname = {json.dumps(name)}\n')
    with pytest.raises(ScenarioError, match=r"key 'name'") as e:
        twin.load_scenario(f)
    assert str(f) in str(e.value)
    with pytest.raises(ScenarioError, match=r"key 'name'"):
        twin.load_scenario("normal", name=name)


@pytest.mark.parametrize("command", ["simulate", "mission"])
def test_a_name_with_dot_dot_writes_nothing_outside_out(tmp_path, capsys, command):
    out = tmp_path / "runs" / "out"
    extra = ["--policy", "random", "--baselines", "random"] if command == "mission" else []
    rc = main([command, "--set", "name=../../escaped", *TINY, *extra, "--out", str(out)])
    assert rc == 2
    one_line_error(capsys, "key 'name'", "../../escaped")
    assert files_under(tmp_path) == set()


def test_simulate_builds_output_paths_inside_out_even_for_a_name_the_config_let_through(tmp_path, capsys,
                                                                                         monkeypatch):
    monkeypatch.setattr(twin.config, "NAME_RE", re.compile(r".+"))
    out = tmp_path / "out"
    assert main(["simulate", "--set", "name=../escaped", *TINY, "--out", str(out)]) == 2
    one_line_error(capsys, "would be written outside")
    assert files_under(tmp_path) == set()
    with pytest.raises(OutputError, match="outside"):
        recording_paths(out, "/etc/x", (".mcap",))


def test_a_link_in_out_does_not_lead_the_recording_outside(tmp_path, capsys):
    out, victim = tmp_path / "out", tmp_path / "victim.txt"
    out.mkdir()
    victim.write_text("keep me")
    (out / "normal-random-seed0.mcap").symlink_to(victim)
    assert main(["simulate", *TINY, "--out", str(out), "--force"]) == 2
    one_line_error(capsys, "would be written outside")
    assert victim.read_text() == "keep me"


def test_simulate_out_must_be_a_writable_folder(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("x")
    assert main(["simulate", *TINY, "--out", str(f)]) == 2
    one_line_error(capsys, str(f), "not a folder")
    assert main(["simulate", *TINY, "--out", "/proc/bordertwin"]) == 2
    one_line_error(capsys, "/proc")


def test_simulate_json_is_strict_json(tmp_path, capsys):
    assert main(["simulate", *TINY, "--json", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out

    def no_constant(c):
        raise AssertionError(f"{c} in the JSON output")

    data = json.loads(text, parse_constant=no_constant)
    assert data["metrics"]["ttd_median_s"] is None  # NaN (no detection in 2 steps) is null
    assert data["recording"] == [str(tmp_path / "normal-random-seed0.mcap")]


@pytest.mark.parametrize("command", ["simulate", "mission"])
@pytest.mark.parametrize("seed", ["-1", "abc", "1.5", "1e3", str(2**64), "9" * 5000])
def test_a_bad_seed_is_one_line(tmp_path, capsys, command, seed):
    extra = ["--policy", "random", "--baselines", "random"] if command == "mission" else []
    with pytest.raises(SystemExit) as e:  # argparse's one-line error (bordertwin.cli.Parser)
        main([command, "--seed", seed, *TINY, *extra, "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    one_line_error(capsys, "--seed")
    assert files_under(tmp_path) == set()


GEOMETRY = [
    ("entry_off_border", '[[map.entry_points]]\nx_m = 9000.0\nweight = 1.0\n', "map.entry_points[0].x_m"),
    ("entry_weights_zero", '[map]\nn_random_entry_points = 0\n[[map.entry_points]]\nx_m = 100.0\nweight = 0.0\n',
     "map.entry_points"),
    ("base_far_off", '[[map.bases]]\nposition = [1e6, 1e6]\n', "map.bases[0].position"),
    ("no_fly_over_default_base",
     '[[map.no_fly]]\npolygon = [[0.0, -1000.0], [5000.0, -1000.0], [5000.0, 3000.0], [0.0, 3000.0]]\n',
     "map.no_fly[0].polygon"),
    ("no_fly_over_given_base", '[[map.bases]]\nposition = [1000.0, 600.0]\n'
     '[[map.no_fly]]\npolygon = [[900.0, 500.0], [1100.0, 500.0], [1100.0, 700.0], [900.0, 700.0]]\n',
     "map.no_fly[0].polygon"),
    ("no_fly_one_point", '[[map.no_fly]]\npolygon = [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]\n', "map.no_fly[0].polygon"),
    ("no_fly_on_a_line", '[[map.no_fly]]\npolygon = [[0.0, 0.0], [10.0, 10.0], [20.0, 20.0]]\n',
     "map.no_fly[0].polygon"),
    ("no_fly_bowtie", '[[map.no_fly]]\npolygon = [[0.0, 0.0], [100.0, 100.0], [100.0, 0.0], [0.0, 100.0]]\n',
     "map.no_fly[0].polygon"),
    ("no_fly_off_map", '[[map.no_fly]]\npolygon = [[1e5, 1e5], [1.001e5, 1e5], [1e5, 1.001e5]]\n',
     "map.no_fly[0].polygon"),
    ("jamming_off_map", '[[map.jamming]]\ncenter = [-5e4, 0.0]\nradius_m = 100.0\n', "map.jamming[0].center"),
]


@pytest.mark.parametrize("text,key", [(t, k) for _, t, k in GEOMETRY], ids=[i for i, _, _ in GEOMETRY])
def test_check_refuses_geometry_that_cannot_work(tmp_path, capsys, text, key):
    f = tmp_path / "geo.toml"
    f.write_text('extends = "normal"\n' + text)
    assert main(["scenario", "check", str(f)]) == 2
    one_line_error(capsys, str(f), f"'{key}'")
    with pytest.raises(ScenarioError, match=re.escape(key)):  # simulate, mission, eval and train refuse it too
        twin.make_env(f)


def test_a_closed_ring_and_a_valid_polygon_pass(tmp_path, capsys):
    f = tmp_path / "ring.toml"
    f.write_text('extends = "normal"\nname = "ring"\n[[map.no_fly]]\n'
                 'polygon = [[100.0, 300.0], [300.0, 300.0], [300.0, 400.0], [100.0, 400.0], [100.0, 300.0]]\n')
    assert main(["scenario", "check", str(f)]) == 0
    assert capsys.readouterr().out.startswith(f"{f}: OK (ring:")


def test_check_loads_the_detector_of_a_camera_scenario(tmp_path, capsys, monkeypatch):
    import twin.detector

    def refuse(self, *a, **k):
        raise ScenarioError("the detector was loaded")

    monkeypatch.setattr(twin.detector.CNNDetector, "__init__", refuse)
    assert main(["scenario", "check", "normal"]) == 2
    one_line_error(capsys, "the detector was loaded")
    f = tmp_path / "analytic.toml"
    f.write_text('extends = "normal"\n[sensor]\nkind = "analytic"\n')
    assert main(["scenario", "check", str(f)]) == 0


def test_weights_that_point_at_nothing_are_refused_at_load(tmp_path, capsys):
    f = tmp_path / "w.toml"
    f.write_text(f'extends = "normal"\n[sensor]\nweights = "{tmp_path}/none.pt"\n')
    assert main(["scenario", "check", str(f)]) == 2
    one_line_error(capsys, str(f), "'sensor.weights'", f"{tmp_path}/none.pt")
    assert main(["simulate", "--scenario", str(f), "--steps", "2", "--no-record"]) == 2
    one_line_error(capsys, "'sensor.weights'")
    twin.load_scenario(f, **{"sensor.kind": "analytic"})  # not used there: no error


def test_an_empty_file_is_an_error_not_silent_defaults(tmp_path, capsys):
    for text in ("", "# only a comment\n\n"):
        f = tmp_path / "empty.toml"
        f.write_text(text)
        assert main(["scenario", "check", str(f)]) == 2
        one_line_error(capsys, str(f), "empty scenario file", "extends")


@pytest.mark.parametrize("content,needle", [
    (bytes(range(256)), "not UTF-8"),
    (b'name = "\xff\xfe"\n', "not UTF-8 text (byte 0xff at offset 8)"),
    (b"a = " + b"[" * 5000 + b"]" * 5000, "nested too deeply"),
    (b"\x00\x01junk", "not valid TOML"),
], ids=["binary", "latin1", "deep", "nul"])
def test_unreadable_contents_are_one_line(tmp_path, capsys, content, needle):
    f = tmp_path / "bad.toml"
    f.write_bytes(content)
    assert main(["scenario", "check", str(f)]) == 2
    one_line_error(capsys, str(f), needle)
    assert main(["simulate", "--scenario", str(f), "--no-record"]) == 2
    one_line_error(capsys, needle)


def test_folders_devices_and_missing_files_are_one_line(tmp_path, capsys):
    (tmp_path / "dir.toml").mkdir()
    for arg, needle in ((tmp_path / "dir.toml", "is a folder"), (tmp_path / "missing.toml", "no such scenario file"),
                        (Path("/dev/null"), "not a regular file"), (Path("x" * 300 + ".toml"), "cannot read it")):
        assert main(["scenario", "check", str(arg)]) == 2
        one_line_error(capsys, needle)
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (twin.config.MAX_FILE_BYTES + 1))
    assert main(["scenario", "check", str(big)]) == 2
    one_line_error(capsys, str(big), "too large")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a chmod 000 file anyway")
def test_an_unreadable_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "secret.toml"
    f.write_text('extends = "normal"\n')
    f.chmod(0)
    try:
        assert main(["scenario", "check", str(f)]) == 2
    finally:
        f.chmod(0o600)
    one_line_error(capsys, str(f), "cannot read it")


@pytest.mark.parametrize("overrides,part,key", [
    ({"map.length_m": 100_000.0, "map.depth_m": 20_000.0, "map.cell_m": 1.0}, "map grids", "map.cell_m"),
    ({"sensor.texture_m_per_px": 0.1}, "camera ground texture", "sensor.texture_m_per_px"),
    ({"comms.knowledge_cell_m": 1.0, "n_drones": 5000}, "knowledge maps", "comms.knowledge_cell_m"),
    ({"sensor.resolution_px": 1024, "n_drones": 5000}, "camera frames", "sensor.resolution_px"),
], ids=["cells", "texture", "knowledge", "frames"])
def test_a_map_too_big_for_memory_is_refused_before_allocating(capsys, overrides, part, key):
    with pytest.raises(ScenarioError) as e:
        twin.load_scenario("normal", **overrides)
    msg = str(e.value)
    assert re.search(r"needs about \d+\.\d GiB of memory \(limit 2 GiB", msg) and part in msg and key in msg, msg
    args = [f"--set={k}={v}" for k, v in overrides.items()]
    assert main(["simulate", "--no-record", "--steps", "2", *args]) == 2
    one_line_error(capsys, "GiB")


def test_the_memory_limit_is_documented_and_can_be_raised(monkeypatch):
    need = sum(b for _, b, _ in estimate_memory_bytes(twin.load_scenario("normal")))
    assert need < 2**30  # the shipped scenarios fit easily
    monkeypatch.setenv("BORDERTWIN_MEMORY_LIMIT_GIB", str(need / 2 / 2**30))
    with pytest.raises(ScenarioError, match="BORDERTWIN_MEMORY_LIMIT_GIB"):
        twin.load_scenario("normal")
    monkeypatch.setenv("BORDERTWIN_MEMORY_LIMIT_GIB", "lots")
    with pytest.raises(ScenarioError, match="BORDERTWIN_MEMORY_LIMIT_GIB='lots'"):
        twin.load_scenario("normal")
    monkeypatch.setenv("BORDERTWIN_MEMORY_LIMIT_GIB", "4000")
    twin.load_scenario("normal", **{"sensor.texture_m_per_px": 0.1})


@pytest.mark.parametrize("text,key", [
    ("[map]\nborder_amplitude_m = 1e300", "map.border_amplitude_m"),
    ("[map]\nborder_amplitude_m = inf", "map.border_amplitude_m"),
    ("[reward]\nw_crash = -1e300", "reward.w_crash"),
    ("[wind]\nmean_speed_mps = nan", "wind.mean_speed_mps"),
    ("[intruders]\nfoot_speed_mps = [1.0, inf]", "intruders.foot_speed_mps[1]"),
    ("[[map.jamming]]\ncenter = [1e200, 0.0]", "map.jamming[0].center[0]"),
    ("[map]\nterrain_seed = 99999999999999999999", "map.terrain_seed"),
], ids=["huge", "inf", "minus_huge", "nan", "inf_in_array", "huge_in_array", "huge_int"])
def test_every_number_is_finite_and_sane(tmp_path, capsys, text, key):
    f = tmp_path / "num.toml"
    f.write_text('extends = "normal"\n' + text + "\n")
    assert main(["scenario", "check", str(f)]) == 2
    one_line_error(capsys, str(f), f"'{key}'")


def test_curriculum_stages_are_checked_like_scenarios(tmp_path, capsys):
    f = tmp_path / "cur.toml"
    for stage, needle in (('name = "../x"', "stages[0].name"), ("scenario = 3", "stages[0].scenario"),
                          ("threshold = nan", "stages[0].threshold"), ('promote_metric = ["a"]', "promote_metric"),
                          ('overrides = { map = { bases = [{ position = [1e6, 0.0] }] } }', "map.bases[0]")):
        f.write_text(f"[[stages]]\n{stage}\n")
        assert main(["scenario", "check", str(f)]) == 2
        one_line_error(capsys, str(f), needle)
    f.write_text('[[stages]]\nname = "s1"\noverrides = { map = { no_fly = [{ polygon = [[0.0, -1000.0], '
                 '[5000.0, -1000.0], [5000.0, 3000.0], [0.0, 3000.0]] }] } }\n')
    assert main(["scenario", "check", str(f)]) == 2  # found only by building the stage's world
    one_line_error(capsys, "stage 's1'", "map.no_fly[0].polygon", "covers the base")


def test_a_long_bad_value_is_shown_short(tmp_path):
    f = tmp_path / "long.toml"
    f.write_text('extends = "normal"\n[swarm]\nn_drones = "' + "x" * 10_000 + '"\n')
    with pytest.raises(ScenarioError) as e:
        twin.load_scenario(f)
    assert len(str(e.value)) < 300 and "swarm.n_drones" in str(e.value)
