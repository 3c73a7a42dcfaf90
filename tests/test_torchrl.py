"""TorchRL interop (docs/interop.md): the env through ``PettingZooWrapper`` with the settings the doc gives,
its info keys in the tensordict, an episode that loses drones, and TorchRL's own MAPPO recipe on it.

TorchRL is a dev extra (CI installs it); it is imported inside the tests, not at module level, so that
collecting the suite does not pay its ~5 s import on every pytest worker.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import twin
from twin.records import ACTIVE, DRONE_STATUS, FAILED
from twin.torchrl_compat import FlatInfos, flatten_info

N = 4
STEPS = 40
G = "drone"  # TorchRL's group for drone_0 .. drone_3 (agents named <group>_<int> are grouped by name)
# A small corridor on the analytic sensor (cheap steps); one drone of four fails at t = 20 s, so every
# episode loses one mid-way and the other three are truncated at STEPS.
TINY = {"map.length_m": 800.0, "map.depth_m": 600.0, "map.entry_points": [], "map.no_fly": [], "map.obstacles": [],
        "sensor.kind": "analytic", "failures.scheduled": [{"time_s": 20.0, "fraction": 0.25}]}
INFO_KEYS = {f"reward_terms/{t}" for t in twin.REWARD_TERMS} | {"battery_wh", "status"}


def torchrl_env(base=None, **kw):
    """The env as docs/interop.md wraps it."""
    from torchrl.envs import PettingZooWrapper

    base = twin.make_env("normal", n_drones=N, max_steps=STEPS, **TINY) if base is None else base
    settings = dict(return_state=True, group_map=None, use_mask=True, done_on_any=False, categorical_actions=False,
                    seed=0)
    with warnings.catch_warnings():  # "PettingZoo in TorchRL is tested using version == 1.24.3"
        warnings.simplefilter("ignore", UserWarning)
        return PettingZooWrapper(FlatInfos(base), **{**settings, **kw})


def live_reward_sums(td) -> tuple[torch.Tensor, torch.Tensor]:
    """Per step, over the drones that acted (mask before the step): the reward and its terms, summed.
    The team share moves reward between drones, not in or out, so the two agree whatever its value."""
    acted = td[G, "mask"].float()
    terms = sum(td["next", G, "info", f"reward_terms/{t}"] for t in twin.REWARD_TERMS)
    return (td["next", G, "reward"].squeeze(-1) * acted).sum(-1), (terms * acted).sum(-1)


def test_flatten_info_joins_nested_keys():
    assert flatten_info({"a": {"b": 1, "c": {"d": 2.5}}, "e": 3}) == {"a/b": 1, "a/c/d": 2.5, "e": 3}
    env = FlatInfos(twin.make_env("normal", n_drones=2, max_steps=3, **TINY))
    _, infos = env.reset(seed=0)
    assert set(infos["drone_0"]) == INFO_KEYS
    _, _, _, _, infos = env.step({a: np.zeros(twin.ACTION_DIM, np.float32) for a in env.agents})
    assert set(infos["drone_1"]) == INFO_KEYS and env.agents == env.unwrapped.agents
    assert env.state().shape == env.state_space.shape


def test_wrapper_specs_infos_and_an_episode_that_loses_a_drone():
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    # The nested reward_terms dict is what the raw env gives; TorchRL 0.15 cannot make a spec of a dict.
    with pytest.raises(RuntimeError, match="infer dtype of dict"), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        PettingZooWrapper(twin.make_env("normal", n_drones=N, max_steps=STEPS, **TINY), use_mask=True)

    env = torchrl_env()
    assert env.group_map == {G: [f"drone_{i}" for i in range(N)]}
    check_env_specs(env, seed=0)
    td = env.reset(seed=0)
    info = td[G, "info"]
    assert set(info.keys()) == INFO_KEYS
    assert all(info[k].shape == (N,) and info[k].dtype == torch.float32 for k in INFO_KEYS)
    assert torch.equal(info["battery_wh"], torch.full((N,), 77.0))  # the Mavic 3E pack, full at reset
    assert all(torch.all(info[f"reward_terms/{t}"] == 0) for t in twin.REWARD_TERMS)
    assert torch.all(info["status"] == ACTIVE) and torch.all(td[G, "mask"])
    assert td["state"].shape == (env.unwrapped.state_dim,)

    roll = env.rollout(10 * STEPS, break_when_any_done=True)  # stops at the root done: the episode's end
    assert roll.batch_size == (STEPS,)
    nxt = roll["next"]
    assert set(nxt[G, "info"].keys()) == INFO_KEYS and nxt[G, "info", "status"].shape == (STEPS, N)
    assert not nxt["done"][:-1].any() and nxt["truncated"][-1].item() and not nxt["terminated"][-1].item()
    term = nxt[G, "terminated"].squeeze(-1)
    lost = term[-1]
    assert lost.sum().item() == 1  # the scheduled failure; the others fly to the end
    died = int(lost.nonzero()[0, 0])
    k = int(term[:, died].nonzero()[0, 0])  # the step it fails in
    assert k == 19  # t = 20 s at 1 s per step
    # In its last step the drone reports why it left; from then on it is masked out, and TorchRL zero-fills
    # its entries (status 0 reads "active": trust the mask) and marks it terminated *and* truncated.
    assert DRONE_STATUS[int(nxt[G, "info", "status"][k, died])] == "failed" == DRONE_STATUS[FAILED]
    assert roll[G, "mask"][k, died] and not nxt[G, "mask"][k:, died].any()
    assert torch.all(nxt[G, "reward"][k + 1:, died] == 0) and torch.all(nxt[G, "observation"][k + 1:, died] == 0)
    assert nxt[G, "truncated"][k + 1:, died].all() and not nxt[G, "truncated"][k, died]
    alive = ~lost
    assert roll[G, "mask"][:, alive].all() and nxt[G, "truncated"][-1, alive].all()
    rew, terms = live_reward_sums(roll)
    torch.testing.assert_close(rew, terms, rtol=1e-5, atol=1e-5)
    assert (nxt[G, "info", "battery_wh"][-1, alive] < 77.0).all()
    # Per drone, the terms are the reward only without team sharing.
    per_drone = sum(nxt[G, "info", f"reward_terms/{t}"] for t in twin.REWARD_TERMS)
    acted = roll[G, "mask"]
    assert not torch.allclose(nxt[G, "reward"].squeeze(-1)[acted], per_drone[acted], atol=1e-4)
    solo = torchrl_env(twin.make_env("normal", n_drones=N, max_steps=STEPS, **TINY, **{"reward.team_share": 0.0}))
    roll = solo.rollout(STEPS)
    per_drone = sum(roll["next", G, "info", f"reward_terms/{t}"] for t in twin.REWARD_TERMS)
    acted = roll[G, "mask"]
    torch.testing.assert_close(roll["next", G, "reward"].squeeze(-1)[acted], per_drone[acted], rtol=1e-5, atol=1e-5)

    # Without the mask, TorchRL refuses a step that lacks a drone; with its default done_on_any (any()
    # for a parallel env) the episode would end at the first loss.
    with pytest.raises(ValueError, match="use_mask=True"):
        torchrl_env(use_mask=False).rollout(STEPS, break_when_any_done=False)
    assert torchrl_env(done_on_any=None).rollout(10 * STEPS).batch_size == (k + 1,)


@pytest.mark.slow
def test_torchrl_mappo_recipe_trains_on_the_env():
    """TorchRL's multi-agent PPO tutorial (MultiAgentMLP actor with TanhNormal, centralised MultiAgentMLP critic,
    GAE, ClipPPOLoss, a collector and a replay buffer), on 4 drones for 2560 agent-steps."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.collectors import Collector  # TorchRL >= 0.12's name for SyncDataCollector
    from torchrl.data.replay_buffers import ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.data.replay_buffers.storages import LazyTensorStorage
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    torch.manual_seed(0)
    env = torchrl_env()
    frames, minibatch, iters, epochs = 4 * STEPS, STEPS, 4, 2
    obs_dim = env.observation_spec[G, "observation"].shape[-1]
    act_spec = env.full_action_spec_unbatched[env.action_key]
    assert env.action_key == (G, "action") and env.reward_key == (G, "reward") and act_spec.shape == (N, 5)

    actor_net = nn.Sequential(
        MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=2 * act_spec.shape[-1], n_agents=N, centralised=False,
                      share_params=True, depth=2, num_cells=64, activation_class=nn.Tanh),
        NormalParamExtractor())
    policy = ProbabilisticActor(
        module=TensorDictModule(actor_net, in_keys=[(G, "observation")], out_keys=[(G, "loc"), (G, "scale")]),
        spec=act_spec, in_keys=[(G, "loc"), (G, "scale")], out_keys=[env.action_key],
        distribution_class=TanhNormal, distribution_kwargs={"low": act_spec.space.low, "high": act_spec.space.high},
        return_log_prob=True)
    critic_net = MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=1, n_agents=N, centralised=True,
                               share_params=True, depth=2, num_cells=64, activation_class=nn.Tanh)
    critic = TensorDictModule(critic_net, in_keys=[(G, "observation")], out_keys=[(G, "state_value")])

    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * iters,
                          auto_register_policy_transforms=False)  # feed-forward: needs no InitTracker
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames), sampler=SamplerWithoutReplacement(),
                          batch_size=minibatch)
    loss_module = ClipPPOLoss(actor_network=policy, critic_network=critic, clip_epsilon=0.2, entropy_coeff=1e-4,
                              normalize_advantage=False)  # the tutorial: no normalising across the agent dim
    loss_module.set_keys(reward=env.reward_key, action=env.action_key, value=(G, "state_value"),
                         done=(G, "done"), terminated=(G, "terminated"))  # per-drone dones, as the env gives them
    loss_module.loss_mask_key = (G, "mask")  # lost drones' zero-filled steps stay out of the loss
    loss_module.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.9)
    optim = torch.optim.Adam(loss_module.parameters(), 3e-4)
    actor0 = [p.detach().clone() for p in policy.parameters()]
    critic0 = [p.detach().clone() for p in critic.parameters()]

    def batch_losses(td):
        with torch.no_grad():
            out = loss_module(td)
        return float(out["loss_objective"]), float(out["loss_critic"])

    critic_fit, losses = [], []
    for data in collector:
        assert data.batch_size == (frames,)
        with torch.no_grad():
            loss_module.value_estimator(data, params=loss_module.critic_network_params,
                                        target_params=loss_module.target_critic_network_params)
        flat = data.reshape(-1)
        before = batch_losses(flat)
        buffer.extend(flat)
        for _ in range(epochs):
            for _ in range(frames // minibatch):
                out = loss_module(buffer.sample())
                loss = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                losses.append(loss.item())
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), 1.0)
                optim.step()
                optim.zero_grad()
        critic_fit.append((before[1], batch_losses(flat)[1]))
        collector.update_policy_weights_()
    collector.shutdown()

    assert len(losses) == iters * epochs * frames // minibatch and np.isfinite(losses).all()
    assert max((p - q).abs().max().item() for p, q in zip(policy.parameters(), actor0, strict=True)) > 1e-4
    assert max((p - q).abs().max().item() for p, q in zip(critic.parameters(), critic0, strict=True)) > 1e-4
    # The critic fits the returns of the batch it trained on.
    assert all(after < before for before, after in critic_fit), critic_fit

    # The last batch: 4 whole episodes, each ending at its truncation, one drone lost in each.
    nxt = data["next"]
    assert int(nxt["done"].sum()) == frames // STEPS and nxt["truncated"][STEPS - 1 :: STEPS].all()
    assert all(nxt[G, "info", k].shape == (frames, N) for k in INFO_KEYS)
    assert (~data[G, "mask"]).sum().item() == (frames // STEPS) * (STEPS - 20)  # one drone, 20 steps/episode
    rew, terms = live_reward_sums(data)
    torch.testing.assert_close(rew, terms, rtol=1e-5, atol=1e-5)
    assert torch.all(nxt[G, "reward"][~data[G, "mask"]] == 0)
    assert data[G, "action"].abs().max() <= 1.0 and data["advantage"].shape == (frames, N, 1)

    # The mask is honoured: what sits in a masked-out drone's advantage and target changes nothing.
    masked = ~data[G, "mask"]
    junk = data.reshape(-1).clone()
    junk["advantage"][masked] = 1e3
    junk["value_target"][masked] = -1e3
    torch.testing.assert_close(batch_losses(junk), batch_losses(data.reshape(-1)))
