"""Where commands may write: one place for the output-path rules every command follows.

    out = output_dir(args.out)                               # a folder that exists (created) and is writable
    path = output_file(args.rrd, force=args.force, inputs=[args.file])
    path = inside(out, f"{name}.mcap")                       # never a path that leaves ``out``
    print(to_json(report))                                   # strict JSON: NaN and infinities are null

Rules: nothing is written outside the folder the user named, nothing is overwritten without
``--force``, no input is ever an output, and the kernel's pseudo file systems are never outputs.
Every refusal is a :class:`OutputError` (a one-line user error, exit status 2) raised before
anything is written.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from pathlib import Path

PSEUDO_FS = (Path("/proc"), Path("/sys"), Path("/dev"))


class OutputError(ValueError):
    """An output path that cannot or must not be written; the message names it and why."""


def _check_not_pseudo(path: Path, label: str) -> None:
    resolved = path.resolve()
    for root in PSEUDO_FS:
        if resolved == root or root in resolved.parents:
            raise OutputError(f"{label} {path}: {root} is not a place for output")


def _nearest_existing(path: Path) -> Path:
    p = path.resolve()
    while not p.exists():
        p = p.parent
    return p


def output_dir(path: str | Path, label: str = "--out") -> Path:
    """Create ``path`` (and parents) if needed and return it; refuse a file, a read-only place or a pseudo fs."""
    path = Path(path)
    _check_not_pseudo(path, label)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{label} {path}: exists and is not a folder")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise OutputError(f"{label} {path}: {base} is not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(f"{label} {path}: {base} is not writable")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{label} {path}: cannot create it ({e.strerror})") from None
    return path


def same_file(a: Path, b: Path) -> bool:
    """True when ``a`` and ``b`` name one file (after links), whether or not it exists."""
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def output_file(path: str | Path, *, force: bool = False, inputs: Iterable[str | Path] = (),
                label: str = "output") -> Path:
    """Check that ``path`` may be written: not an input, not a folder, not existing unless ``force``,
    its folder exists and is writable, not on a pseudo fs. Returns it; writes nothing."""
    path = Path(path)
    _check_not_pseudo(path, label)
    for src in inputs:
        if same_file(path, Path(src)):
            raise OutputError(f"{label} {path} is the input {src}: an input is never overwritten")
    if path.is_dir():
        raise OutputError(f"{label} {path}: is a folder, not a file")
    if path.exists() and not force:
        raise OutputError(f"{label} {path} exists (use --force to overwrite)")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"{label} {path}: no such folder {parent}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{label} {path}: {parent} is not writable")
    return path


def inside(out_dir: str | Path, name: str | Path) -> Path:
    """``out_dir / name``, refused when ``name`` is absolute or climbs out of ``out_dir`` (``..``, links)."""
    out_dir = Path(out_dir)
    name = Path(name)
    if name.is_absolute() or ".." in name.parts:
        raise OutputError(f"{str(name)!r} would be written outside {out_dir}")
    target = out_dir / name
    if out_dir.resolve() not in target.resolve().parents:
        raise OutputError(f"{str(name)!r} would be written outside {out_dir}")
    return target


def finite_or_none(v):
    """``v`` with every NaN or infinite float (also inside dicts, lists, tuples, numpy scalars) made None."""
    if isinstance(v, dict):
        return {k: finite_or_none(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_or_none(x) for x in v]
    if hasattr(v, "item") and getattr(v, "ndim", None) == 0:
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def to_json(v, indent: int | None = 2) -> str:
    """Strict JSON text (RFC 8259 has no NaN or Infinity): non-finite numbers become ``null``."""
    return json.dumps(finite_or_none(v), indent=indent, allow_nan=False)
