"""``KEY=VALUE`` arguments: the one parser behind ``--set``, ``--sweep`` and policy parameters.

    parse_key_values(["sensor.kind=analytic", "n_drones=8"], "--set")  # {"sensor.kind": "analytic", "n_drones": 8}
    split_key_value("wind.mean_speed_mps=2,6", "--sweep")               # ("wind.mean_speed_mps", "2,6")
    parse_value("0.5"), parse_value("True"), parse_value("[1, 2]")      # 0.5, True, [1, 2]

A value is JSON if it parses as JSON (numbers, ``true``, lists, quoted strings), else
``true``/``false`` in any case, else an integer or a float (``1e3``, ``nan``), else the
text itself, stripped. What the value must be is checked where it is used (a scenario
key by ``twin.config``, a policy parameter by its current type). A malformed item
raises :class:`KeyValueError`, one line naming the argument.
"""

from __future__ import annotations

import json
from collections.abc import Iterable


class KeyValueError(ValueError):
    """A ``KEY=VALUE`` item without ``=`` or with an empty key (the message names the argument)."""


def parse_value(text: str) -> object:
    """The typed value of one ``VALUE`` (see the module docstring)."""
    t = text.strip()
    try:
        return json.loads(t)
    except json.JSONDecodeError:
        pass
    except RecursionError:
        raise KeyValueError(f"{t[:40]}...: nested too deeply") from None
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    for kind in (int, float):
        try:
            return kind(t)
        except ValueError:
            pass
    return t


def split_key_value(item: str, what: str = "--set") -> tuple[str, str]:
    """``"a.b = 1"`` -> ``("a.b", "1")``: the stripped key and the raw value text."""
    key, eq, value = item.partition("=")
    if not eq:
        raise KeyValueError(f"{what} expects KEY=VALUE, got {item!r}")
    if not key.strip():
        raise KeyValueError(f"{what} expects KEY=VALUE with a non-empty KEY, got {item!r}")
    return key.strip(), value


def parse_key_values(items: Iterable[str], what: str = "--set") -> dict[str, object]:
    """``["a.b=1", "c=[1, 2]", "d=x"]`` -> ``{"a.b": 1, "c": [1, 2], "d": "x"}`` (a repeated key: the last wins)."""
    out: dict[str, object] = {}
    for item in items:
        key, value = split_key_value(item, what)
        out[key] = parse_value(value)
    return out
