"""Checkpoints of MARL training runs: save, safe load, and shape checks.

A checkpoint is one ``torch.save`` file holding only tensors, numbers, strings
and plain containers, so it always loads with ``torch.load(weights_only=True)``
(no arbitrary unpickling)::

    {
      "format": "bordertwin-marl/1",
      "algo": "mappo" | "maddpg" | "qmix",
      "config": "<JSON of the hyperparameter dataclass>",
      "spec": {"obs_dim": 126, "action": "box5" | "discrete27", ...},
      "models": {"actor": state_dict, ...},        # network weights
      "optim": {"actor": optimizer state_dict, ...},
      "extra": {...},                             # normalizer stats, counters, curriculum stage
      "rng": {"torch": ByteTensor, "numpy": "<JSON of the bit generator state>"},
    }

``check_spec`` compares the spec with an env and raises :class:`CheckpointError`
(a ``PolicyError``) naming what differs, e.g. a policy trained on another
observation layout.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from agents.registry import PolicyError

FORMAT = "bordertwin-marl/1"


class CheckpointError(PolicyError):
    """Unreadable checkpoint, or one made for another env shape."""


def env_spec(env, discrete: bool = False) -> dict:
    """What a policy's networks depend on: observation size and action kind."""
    base = getattr(env, "unwrapped", env)
    return {"obs_dim": int(base.obs_dim), "action": "discrete27" if discrete else "box5"}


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


def check_spec(data: dict, env, path: Path | str = "checkpoint", discrete: bool | None = None) -> None:
    """Raise CheckpointError when the checkpoint does not fit ``env``'s observation/action shape."""
    want = data["spec"]
    have = env_spec(env, discrete=want["action"].startswith("discrete") if discrete is None else discrete)
    for key in ("obs_dim", "action"):
        if want.get(key) != have[key]:
            raise CheckpointError(
                f"{path}: trained for {key}={want.get(key)}, but this env has {key}={have[key]} "
                f"(observation settings of the scenario differ from the training run's)"
            )


def restore_rng(data: dict, np_rng: np.random.Generator | None = None) -> None:
    torch.set_rng_state(data["rng"]["torch"])
    if np_rng is not None and data["rng"]["numpy"]:
        np_rng.bit_generator.state = json.loads(data["rng"]["numpy"])


def export_policy(src: Path | str, dst: Path | str) -> Path:
    """Write the actor of checkpoint ``src`` alone (no critic, optimizer or RNG) to ``dst``:
    what ``policy.pt`` and the shipped weights are."""
    data = load(src)
    out = {
        "format": FORMAT,
        "algo": data["algo"],
        "config": json.dumps(data["config"]),
        "spec": data["spec"],
        "models": {"actor": data["models"]["actor"]},
        "optim": {},
        "extra": {k: data["extra"][k] for k in ("global_step", "stage") if k in data["extra"]},
        "rng": {"torch": torch.get_rng_state(), "numpy": ""},
    }
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, dst)
    return dst
