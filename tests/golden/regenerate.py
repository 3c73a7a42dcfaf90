"""The golden logs: small fixed-seed recordings that pin the twin's behaviour.

    make golden                        # = python -m tests.golden.regenerate

rewrites ``tests/golden/*.mcap`` on purpose after an intended behaviour change.
``tests/golden/test_golden.py`` re-runs each case, decodes every message of both
files into a canonical form (:func:`canonical`: the ``bordertwin`` metadata minus
:data:`VOLATILE_METADATA`, then per message its topic, log time and the protobuf as a
dict with every field) and compares them with :data:`REL_TOL` / :data:`ABS_TOL`
on floats (exact on everything else); it also runs ``verify`` on each golden file.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from google.protobuf.json_format import MessageToDict

from agents.episode import run_episode
from agents.registry import make_policy
from recorders import EPOCH_NS, attach_recorders, close_recorders
from replay.reader import decoder_for_scan, scan
from twin.env import make_env

GOLDEN_DIR = Path(__file__).resolve().parent
REL_TOL = 1e-9  # relative float tolerance of the golden comparison
ABS_TOL = 1e-9  # absolute float tolerance (values near zero)
N_DRONES = 4
STEPS = 60
POLICY = "random"
# not compared: the package version, and the resolved scenario (an input; keys added to
# twin.config change it without changing behaviour; what the scenario does shows in
# the header and the messages)
VOLATILE_METADATA = ("bordertwin_version", "scenario_resolved")


@dataclass(frozen=True)
class GoldenCase:
    name: str  # file stem in tests/golden/
    scenario: str  # built-in scenario
    seed: int
    overrides: dict = field(default_factory=dict)  # dotted-key scenario overrides


CASES = (  # normal flies the default camera + CNN sensor; the other two the analytic one
    GoldenCase("normal", "normal", 0),
    GoldenCase("adversarial", "adversarial", 1, {"sensor.kind": "analytic"}),
    GoldenCase("agent_loss", "agent_loss", 2, {"sensor.kind": "analytic",
                                               "failures.scheduled": [{"time_s": 30.0, "fraction": 0.25}]}),
)


def record_case(case: GoldenCase, out_dir: Path) -> Path:
    """Fly ``case`` and record it (no images) to ``out_dir/<name>.mcap``."""
    env = make_env(case.scenario, n_drones=N_DRONES, max_steps=STEPS, **case.overrides)
    recs = attach_recorders(env, out_dir, case.name, images=False, policy_name=POLICY, force=True)
    try:
        run_episode(env, make_policy(POLICY, env), seed=case.seed)
    finally:
        close_recorders(env, recs)
    return Path(out_dir) / f"{case.name}.mcap"


def canonical(path: Path) -> tuple[dict, list[tuple[str, int, dict]]]:
    """(metadata, [(topic, log_time_ns, message as dict)]) of a recording."""
    sc = scan(path)
    meta = {k: v for k, v in sc.metadata.get("bordertwin", {}).items() if k not in VOLATILE_METADATA}
    meta["header"] = json.loads(meta.get("header", "null"))
    decode = decoder_for_scan(sc)
    msgs = [(m.topic, m.log_time_ns, MessageToDict(decode(m), always_print_fields_with_no_presence=True,
                                                   preserving_proto_field_name=True)) for m in sc.messages]
    return meta, msgs


def first_difference(a, b, where: str = "") -> str | None:
    """Path and values of the first difference between two canonical values, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}.{k}: only in {'golden' if k in a else 'new run'}"
            d = first_difference(a[k], b[k], f"{where}.{k}")
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} items in golden vs {len(b)} now"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = first_difference(x, y, f"{where}[{i}]")
            if d:
                return d
        return None
    numbers = isinstance(a, float | int) and isinstance(b, float | int)
    if numbers and not isinstance(a, bool) and not isinstance(b, bool):
        if a == b or (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=REL_TOL, abs_tol=ABS_TOL):
            return None
        return f"{where}: golden {a!r} vs now {b!r}"
    return None if a == b else f"{where}: golden {a!r} vs now {b!r}"


def compare(golden: Path, now: Path) -> str | None:
    """None if the two recordings agree; else which topic / step / field differs."""
    gm, gmsgs = canonical(golden)
    nm, nmsgs = canonical(now)
    d = first_difference(gm, nm, "metadata")
    if d:
        return d
    if len(gmsgs) != len(nmsgs):
        return f"message count: golden {len(gmsgs)} vs now {len(nmsgs)}"
    for k, ((gt, gtime, gd), (nt, ntime, nd)) in enumerate(zip(gmsgs, nmsgs, strict=True)):
        step = f"step {gd['step']}" if gt == "/bordertwin/state" else f"t = {(gtime - EPOCH_NS) / 1e9:g} s"
        if (gt, gtime) != (nt, ntime):
            return f"message #{k}: golden {gt} at {gtime} vs now {nt} at {ntime}"
        d = first_difference(gd, nd, "")
        if d:
            return f"topic {gt}, message #{k} ({step}), field {d.lstrip('.')}"
    return None


def main() -> None:
    for case in CASES:
        with tempfile.TemporaryDirectory() as d:
            path = record_case(case, Path(d))
            target = GOLDEN_DIR / path.name
            target.write_bytes(path.read_bytes())
        print(f"wrote {target} ({target.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
