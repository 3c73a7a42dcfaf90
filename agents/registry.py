"""Built-in policy names and checkpoint paths, resolved to Policy objects.

Every tool that takes ``--policy`` / ``--policies`` goes through :func:`make_policy`.
"""

from __future__ import annotations

from pathlib import Path

from agents.baselines import RandomWalk, RulePatrol
from agents.central import CentralControl
from agents.idleness import IdlenessPatroller
from agents.policy import Policy, PolicyError

BUILTIN = {
    "random": RandomWalk,  # uncoordinated random walk with battery return
    "rule": RulePatrol,  # fixed lawnmower per corridor segment
    "central": CentralControl,  # central planner over the comms model
    "idleness": IdlenessPatroller,  # decentralized idleness-greedy Voronoi patrol
    "marl": None,  # the shipped MAPPO policy (agents.marl_policy.load_shipped; reads the env's observation size)
}

__all__ = ["BUILTIN", "PolicyError", "make_policy", "policy_names"]


def policy_names() -> list[str]:
    return list(BUILTIN)


def make_policy(name: str, env=None) -> Policy:
    """A built-in name, or a path to a checkpoint (``.pt``) of a trained policy."""
    if name in BUILTIN and BUILTIN[name] is not None:
        return BUILTIN[name]()
    from agents.marl_policy import load_checkpoint, load_shipped  # torch: imported only for learned policies

    if name == "marl":
        return load_shipped(env)
    p = Path(name)
    if p.suffix == ".pt" or p.exists():
        if not p.is_file():
            raise PolicyError(f"{name}: no such checkpoint file")
        return load_checkpoint(p, env)
    raise PolicyError(f"unknown policy '{name}' (built-ins: {', '.join(BUILTIN)}; or a .pt checkpoint path)")
