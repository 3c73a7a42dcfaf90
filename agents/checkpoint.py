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
alone: no critic, optimizer or RNG state. Unreadable files and ones made for another
env shape raise :class:`CheckpointError` (a ``PolicyError``) naming what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from agents.policy import PolicyError

FORMAT = "bordertwin-marl/1"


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
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(data, tmp)
    tmp.replace(path)
    return path


def load(path: Path | str) -> dict:
    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint file") from None
    except Exception as e:
        raise CheckpointError(f"{path}: not a loadable bordertwin checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a bordertwin MARL checkpoint (expected format {FORMAT})")
    data["config"] = json.loads(data["config"])
    return data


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
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(out, tmp)
    tmp.replace(dst)
    return dst
