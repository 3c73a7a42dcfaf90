"""Policies for bordertwin: MARL learners and the baselines they are compared with.

``agents`` uses the env only through the PettingZoo API, ``env.state()`` and the
documented ``env.oracle()`` view.
"""

from agents.policy import Policy, PolicyError
from agents.registry import make_policy, policy_names

__all__ = ["Policy", "PolicyError", "make_policy", "policy_names"]
