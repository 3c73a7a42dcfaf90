"""``FlatInfos``: the env with one level of info keys, for wrappers that take only tensors as info values.

TorchRL's ``PettingZooWrapper`` (0.15) builds one spec entry per info key with
``torch.as_tensor(value)``, which fails on the nested ``infos[agent]["reward_terms"]``
dict ("Could not infer dtype of dict"). This wrapper joins nested keys with ``/``:

    infos[agent] = {"reward_terms/coverage": float, ..., "battery_wh": float, "status": int}

Everything else (observations, rewards, dones, ``agents``, ``state()``, spaces) passes
through unchanged. ``tensordict``'s ``td.unflatten_keys("/")`` nests them back.
Pure PettingZoo: this module imports no TorchRL. Usage: ``docs/interop.md``.
"""

from __future__ import annotations

from collections.abc import Mapping

from pettingzoo.utils.wrappers import BaseParallelWrapper

SEP = "/"


def flatten_info(info: Mapping, prefix: str = "") -> dict:
    """``{"a": {"b": 1}, "c": 2}`` -> ``{"a/b": 1, "c": 2}``, to any depth, in key order."""
    out = {}
    for k, v in info.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten_info(v, key + SEP))
        else:
            out[key] = v
    return out


class FlatInfos(BaseParallelWrapper):
    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, {a: flatten_info(i) for a, i in infos.items()}

    def step(self, actions):
        obs, rew, term, trunc, infos = self.env.step(actions)
        return obs, rew, term, trunc, {a: flatten_info(i) for a, i in infos.items()}
