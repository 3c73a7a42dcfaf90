"""Checkpoints of MARL training runs: save, safe load, and shape checks.

A checkpoint is one ``torch.save`` file holding only tensors, numbers, strings
and plain containers, so it always loads with ``torch.load(weights_only=True)``
(no arbitrary unpickling)::

    {
      "format": "bordertwin-marl/1",
      "algo": "mappo" | "maddpg" | "qmix",          # the actor's kind (BC writes mappo actors)
      "config": "<JSON of the experiment and algorithm configs, one flat dict>",
      "spec": {"obs_dim": 126, "action": "box5" | "discrete27", ...},
      "models": {"actor": state_dict, ...},        # network weights
      "optim": {"actor": optimizer state_dict, ...},
      "extra": {...},                             # trainer, normalizer stats, counters, curriculum stage
      "rng": {"torch": ByteTensor, "numpy": "<JSON of the bit generator state>"},
    }

A policy file (``policy.pt``, the shipped weights) has the same layout with the actor
alone: no critic, optimizer or RNG state. Every file written here gets its sha256 in the
folder's ``SHA256SUMS`` (``sha256sum -c`` format; the shipped ``agents/weights`` has one too),
checked at load. Unreadable, damaged or changed files, missing entries, weights with NaN or
infinities, tensors of other shapes and files made for another env shape raise
:class:`CheckpointError` (a ``PolicyError``) naming the file and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from agents.policy import PolicyError
from twin.digests import compare_tensors, digest_problem, read_torch, record_digest

FORMAT = "bordertwin-marl/1"
REQUIRED = {"algo": str, "config": str, "spec": dict, "models": dict}
"""Entries every checkpoint and policy file has, and their types (``optim``, ``extra`` and ``rng`` are
checked where a resume reads them)."""


class CheckpointError(PolicyError):
    """Unreadable checkpoint, or one made for another env shape."""


def save(path: Path | str, *, algo: str, config, spec: dict, models: dict, optim: dict | None = None,
         extra: dict | None = None, np_rng: np.random.Generator | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = config if isinstance(config, dict) else vars(config)
    data = {
        "format": FORMAT,
        "algo": algo,
        "config": json.dumps(cfg, default=str),
        "spec": dict(spec),
        "models": {k: m.state_dict() for k, m in models.items()},
        "optim": {k: o.state_dict() for k, o in (optim or {}).items()},
        "extra": dict(extra or {}),
        "rng": {
            "torch": torch.get_rng_state(),
            "numpy": json.dumps(np_rng.bit_generator.state) if np_rng is not None else "",
        },
    }
    return _write(path, data)


def _write(path: Path, data: dict) -> Path:
    """``data`` to ``path`` through a temporary file, and its digest into the folder's ``SHA256SUMS``."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(data, tmp)
    tmp.replace(path)
    record_digest(path)
    return path


def load(path: Path | str, digest_required: bool = False) -> dict:
    """A checkpoint or policy file, checked: it matches its digest in its folder's ``SHA256SUMS`` (when listed;
    ``digest_required`` for shipped weights), it has the bordertwin layout, every weight is finite."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    problem = digest_problem(path, required=digest_required)
    if problem:
        raise CheckpointError(problem)
    data = read_torch(path, CheckpointError, "a loadable bordertwin checkpoint")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a bordertwin MARL checkpoint (expected format {FORMAT})")
    _check_layout(path, data)
    return data


def _check_layout(path: Path, data: dict) -> None:
    for key, kind in REQUIRED.items():
        if not isinstance(data.get(key), kind):
            found = "missing" if key not in data else f"a {type(data[key]).__name__}"
            raise CheckpointError(f"{path}: entry '{key}' is {found}, not a {kind.__name__} (a damaged checkpoint, "
                                  "or not one bordertwin wrote)")
    try:
        data["config"] = json.loads(data["config"])
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: entry 'config' is not JSON ({e})") from None
    if not isinstance(data["config"], dict):
        raise CheckpointError(f"{path}: entry 'config' is not a JSON object")
    for name, state in data["models"].items():
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: models.{name} is a {type(state).__name__}, not a state dict")
        for k, v in state.items():
            if not isinstance(v, torch.Tensor):
                raise CheckpointError(f"{path}: models.{name}.{k} is a {type(v).__name__}, not a tensor")
            if v.is_floating_point() and not torch.isfinite(v).all():
                raise CheckpointError(f"{path}: tensor models.{name}.{k} holds NaN or infinite values")


def spec_value(path: Path | str, data: dict, where: str, key: str, kind: type = int):
    """``data[where][key]`` as ``kind``, or a CheckpointError naming the file and the entry."""
    try:
        v = data[where][key]
        if kind is int and (isinstance(v, bool) or int(v) != v):
            raise ValueError
        return kind(v)
    except KeyError:
        raise CheckpointError(f"{path}: {where} has no '{key}' (a damaged checkpoint, or an older layout)") from None
    except (TypeError, ValueError):
        what = "an integer" if kind is int else f"a {kind.__name__}"
        raise CheckpointError(f"{path}: {where}.{key} = {data[where][key]!r} is not {what}") from None


def load_state(module: torch.nn.Module, models: dict, path: Path | str, name: str) -> None:
    """``module.load_state_dict(models[name])`` after checking that it has the module's tensors in its shapes:
    a CheckpointError naming the file, the model and the first tensor that differs, with both shapes."""
    cls = type(module).__name__
    state = models.get(name)
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: no models.{name} for the {cls} (the file holds "
                              f"{', '.join(models) or 'no models'}; a policy file holds the actor alone)")
    diff = compare_tensors(state, module.state_dict())
    if diff is not None and diff.shape is None:
        raise CheckpointError(f"{path}: models.{name} is not this build's {cls} ({diff.names()}): "
                              "an older checkpoint layout?")
    if diff is not None:
        k, got, want = diff.shape
        raise CheckpointError(f"{path}: models.{name}.{k} is {got} in the file, this build's "
                              f"{cls} expects {want} (an older checkpoint layout, or other settings)")
    module.load_state_dict(state)


def restore_rng(data: dict, np_rng: np.random.Generator | None = None) -> None:
    torch.set_rng_state(data["rng"]["torch"])
    if np_rng is not None and data["rng"]["numpy"]:
        np_rng.bit_generator.state = json.loads(data["rng"]["numpy"])


POLICY_EXTRA = ("global_step", "stage")
"""The ``extra`` entries a policy file keeps."""


def export_policy(src: Path | str, dst: Path | str) -> Path:
    """Write the actor of checkpoint ``src`` alone (no critic, optimizer or RNG) to ``dst``:
    what ``policy.pt`` and the shipped weights are."""
    data = load(src)
    return save_policy(dst, algo=data["algo"], config=data["config"], spec=data["spec"],
                       actor=data["models"]["actor"], extra=data["extra"])


def save_policy(dst: Path | str, *, algo: str, config: dict, spec: dict, actor, extra: dict) -> Path:
    """A policy file from an actor (module or state dict) and the run's config."""
    state = actor.state_dict() if hasattr(actor, "state_dict") else actor
    out = {
        "format": FORMAT,
        "algo": algo,
        "config": json.dumps(config, default=str),
        "spec": dict(spec),
        "models": {"actor": {k: v.detach().clone() for k, v in state.items()}},
        "optim": {},
        "extra": {k: extra[k] for k in POLICY_EXTRA if k in extra},
        "rng": {"torch": torch.get_rng_state(), "numpy": ""},
    }
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    return _write(dst, out)
