"""Built-in policy names and checkpoint paths, resolved to Policy objects.

Every tool that takes ``--policy`` / ``--policies`` goes through :func:`make_policy`.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from agents.policy import Policy

BUILTIN = {
    "random": ("agents.baselines", "RandomWalk", "uncoordinated random walk with battery return"),
    "rule": ("agents.baselines", "RulePatrol", "fixed lawnmower per corridor segment"),
    "central": ("agents.central", "CentralControl", "central planner over the comms model"),
    "idleness": ("agents.idleness", "IdlenessPatroller", "decentralized idleness-greedy Voronoi patrol"),
    "marl": ("agents.marl_policy", "load_shipped", "the shipped MAPPO policy"),
}


class PolicyError(ValueError):
    """Unknown policy name or unreadable checkpoint."""


def policy_names() -> list[str]:
    return list(BUILTIN)


def make_policy(name: str, env=None) -> Policy:
    """A built-in name, or a path to a checkpoint (``.pt``) of a trained policy."""
    if name in BUILTIN:
        module, attr, _ = BUILTIN[name]
        try:
            factory = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:
            raise PolicyError(f"policy '{name}' is not available in this build: {e}") from None
        return factory(env) if attr.startswith("load") else factory()
    p = Path(name)
    if p.suffix == ".pt" or p.exists():
        if not p.is_file():
            raise PolicyError(f"{name}: no such checkpoint file")
        try:
            loader = importlib.import_module("agents.marl_policy").load_checkpoint
        except (ImportError, AttributeError) as e:
            raise PolicyError(f"{name}: checkpoints need the MARL policy module: {e}") from None
        return loader(p, env)
    raise PolicyError(f"unknown policy '{name}' (built-ins: {', '.join(BUILTIN)}; or a .pt checkpoint path)")
