"""Fuzzing scenario files: whatever a file holds, ``scenario check`` and ``simulate`` end with exit status 0, 1
or 2, at most one line on stderr, no exception out of ``main`` and no file outside ``--out``.

The texts start from a tiny scenario's resolved keys; hypothesis replaces values (wrong types, negative, huge,
NaN/inf, strings, arrays, tables), drops keys and adds unknown ones; raw junk bytes and damaged TOML too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import re
import tempfile
import typing
from pathlib import Path
from unittest import mock

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bordertwin.cli import main
from twin.config import Scenario, load_scenario, scenario_to_dict

TINY = {"map.length_m": 600.0, "map.depth_m": 300.0, "map.cell_m": 25.0, "map.entry_points": [], "map.no_fly": [],
        "map.obstacles": [], "map.border_amplitude_m": 40.0, "n_drones": 2, "max_steps": 3, "sensor.kind": "analytic",
        "intruders.initial_count": 1}
BASE = scenario_to_dict(load_scenario("normal", **TINY))
FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
LIMIT_GIB = {"BORDERTWIN_MEMORY_LIMIT_GIB": "0.25"}  # keeps every drawn world small and fast


BARE = re.compile(r"[A-Za-z0-9_-]+")


def toml_string(v: str) -> str:
    return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")


def toml_key(k: str) -> str:
    return k if BARE.fullmatch(k) else toml_string(k)


def toml_value(v) -> str:
    """An inline TOML value: tables as {...}, floats with nan/inf."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return ("nan" if v != v else "inf" if v > 0 else "-inf") if not math.isfinite(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_key(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    return "[" + ", ".join(toml_value(x) for x in v) + "]"


def toml_text(d: dict) -> str:
    return "".join(f"{toml_key(k)} = {toml_value(v)}\n" for k, v in d.items())


def put(d: dict, dotted: str, value) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            return
    d[last] = value


def drop(d: dict, dotted: str) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        d = d.get(p) if isinstance(d, dict) else None
    if isinstance(d, dict):
        d.pop(last, None)


def field_meta(dotted: str) -> dict:
    """The validation metadata (lo, hi, choices) of a scalar key."""
    cls, meta = Scenario, {}
    for part in dotted.split("."):
        meta = dict({f.name: f for f in dataclasses.fields(cls)}[part].metadata)
        cls = typing.get_type_hints(cls)[part]
    return meta


def in_range(key: str):
    """Values a key accepts, edges first: where a valid scenario can still break the world."""
    m, default = field_meta(key), BASE_FLAT[key]
    if m.get("choices"):
        return st.sampled_from(m["choices"])
    if isinstance(default, bool) or not isinstance(default, int | float):
        return st.just(default)
    lo, hi = m.get("lo"), m.get("hi")
    lo = lo if lo is not None else (0 if isinstance(default, int) else -1e9)
    hi = hi if hi is not None else (2**31 if isinstance(default, int) else 1e9)
    edges = st.sampled_from([v for v in (lo, hi, default) if v is not None])
    return st.one_of(edges, st.integers(lo, hi) if isinstance(default, int) else st.floats(lo, hi))


def flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


BASE_FLAT = flat(BASE)
KEYS = list(BASE_FLAT)
TABLES = ["map", "sensor", "wind", "swarm", "name", "extends", "stages"]
scalars = st.one_of(
    st.integers(), st.integers(-3, 3), st.floats(), st.floats(-1e4, 1e4), st.booleans(), st.text(max_size=12),
    st.sampled_from(["camera", "analytic", "river", "straight", "pixels", "classical", "refresh", "mast", "ridge",
                     "normal", "../x", "", "\x00", "/dev/null"]),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=8)
set_in_range = st.sampled_from(KEYS).flatmap(lambda k: st.tuples(st.just("set"), st.just(k), in_range(k)))
mutations = st.lists(st.one_of(
    set_in_range, set_in_range,  # twice: half the edits keep the file valid, so the world gets built
    st.tuples(st.just("set"), st.sampled_from(KEYS), values),
    st.tuples(st.just("drop"), st.sampled_from(KEYS), st.none()),
    st.tuples(st.just("add"), st.sampled_from(["", "map.", "sensor.", "map.no_fly.", "zzz."]), values),
    st.tuples(st.just("table"), st.sampled_from(TABLES), values),
), min_size=1, max_size=4)


def mutated(muts) -> str:
    d = json.loads(json.dumps(BASE))
    for kind, key, value in muts:
        if kind == "set":
            put(d, key, value)
        elif kind == "drop":
            drop(d, key)
        elif kind == "add":
            put(d, key + "unknown_key", value)
        else:
            d[key] = value
    return toml_text(d)


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def run_cli(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err), mock.patch.dict(
            os.environ, LIMIT_GIB):
        rc = main(argv)
    return rc, err.getvalue()


def check_file(content: bytes, simulate: bool = False) -> None:
    """Check (and maybe simulate) ``content`` from an empty working folder; nothing may appear but under out/."""
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        path = root / "fuzz.toml"
        path.write_bytes(content)
        (root / "cwd").mkdir()
        before = tree(root)
        with contextlib.chdir(root / "cwd"):
            rc, err = run_cli(["scenario", "check", str(path)])
            assert rc in (0, 1, 2) and len(err.strip().splitlines()) <= 1, (rc, err)
            assert (rc == 0) == (err == ""), (rc, err)
            assert tree(root) == before
            if simulate and rc == 0:
                rc, err = run_cli(["simulate", "--scenario", str(path), "--steps", "2", "--out", str(root / "out")])
                assert rc == 0 and err == "", (rc, err)  # check said OK, so simulate runs
                assert {p for p in tree(root) - before if not p.startswith("out")} == set()


def test_the_base_scenario_is_valid():
    check_file(toml_text(BASE).encode(), simulate=True)


@FUZZ
@given(mutations)
def test_mutated_scenarios_fail_cleanly(muts):
    check_file(mutated(muts).encode())


@settings(FUZZ, max_examples=60)
@given(st.one_of(st.binary(max_size=200),
                 st.tuples(st.integers(0, 400), st.binary(min_size=1, max_size=8)).map(
                     lambda t: (lambda b: b[:t[0]] + t[1] + b[t[0]:])(toml_text(BASE).encode()))))
def test_junk_bytes_fail_cleanly(content):
    check_file(content)


@settings(FUZZ, max_examples=25)
@given(mutations)
def test_what_check_accepts_simulate_runs_inside_out(muts):
    check_file(mutated(muts).encode(), simulate=True)
