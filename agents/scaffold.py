"""The training scaffold every learner runs in: run folder, resume, checkpoints, evaluation,
curriculum promotion, domain randomization over a scenario folder (the rollouts restart on
each new draw, ``agents.curriculum``), TensorBoard and the progress bar.

    from agents import mappo
    from agents.scaffold import train
    train(mappo.Learner, mappo.EXPERIMENT, mappo.MAPPOConfig(), "runs/mappo")

A learner (one per algorithm file) only collects experience and updates its networks::

    class Learner:
        name: str                 # trainer name: TensorBoard run name, checkpoint "trainer"
        algo: str                 # actor kind in checkpoints: "mappo" | "maddpg" | "qmix"
        spec: dict                # what its networks depend on, e.g. {"obs_dim": 126, "action": "box5"}
        rng: np.random.Generator | None
        def __init__(self, exp, cfg, schedule): ...
        def modules(self) -> dict[str, nn.Module]: ...      # "actor" first: what policy.pt keeps
        def optimizers(self) -> dict[str, Optimizer]: ...
        def state_dict(self) -> dict: ...                   # its counters and normalizers
        def load_state_dict(self, d: dict) -> None: ...
        def start(self, scenario) -> None: ...              # start rollouts on a (new) stage: one scenario,
                                                            # or a list of one per env copy (a folder's draw)
        def stop(self) -> None: ...                         # close them
        def iterate(self, run: Scaffold) -> int: ...        # collect + learn; returns agent-steps
        def policy(self) -> MarlPolicy: ...                 # the deterministic policy to evaluate

A run folder ``OUT`` holds ``tb/<trainer>_<scenario>_s<seed>/`` (TensorBoard: ``train/*``
per finished training episode, ``reward/*`` per-drone episode sums of each reward term,
``eval/*``, ``losses/*``, ``charts/*``, ``curriculum/*``), ``checkpoints/last.pt`` (every
``checkpoint_every`` agent-steps and at the end: what ``--resume`` reads), ``policy.pt``
(the final actor) and ``eval/`` (recordings of the evaluation episodes, when the caller
passes a recorder factory). Resuming with settings that differ from the saved run is
refused, naming them, except the ones in ``agents.experiment.RESUMABLE_CHANGES``,
which are applied and printed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tqdm import tqdm

from agents import checkpoint
from agents.curriculum import Schedule
from agents.episode import run_episode
from agents.experiment import RESUMABLE_CHANGES, ExperimentConfig, config_changes, flat_config
from agents.ray_vec import session as ray_session
from twin import REWARD_TERMS, make_env

PROGRESS_EVERY_S = 0.5
EPISODE_METRICS = ("coverage_pct", "detection_accuracy_pct", "false_alarms_per_h", "energy_wh_per_drone",
                   "drones_lost")


def evaluate(policy, scenario, seed: int, recorder=None) -> dict:
    """One deterministic episode of ``policy`` on ``scenario``: the metrics summary plus reward.
    ``recorder(env)``, if given, attaches recorders and returns a function that finishes them."""
    env = make_env(scenario)
    finish = recorder(env) if recorder else None
    try:
        return run_episode(env, policy, seed=seed)
    finally:
        if finish:
            finish()
        env.close()


class Scaffold:
    """One training run of one learner: owns the step counter, the logs and the files."""

    def __init__(self, out_dir: Path | str, learner, exp: ExperimentConfig, cfg, schedule: Schedule,
                 progress: bool = True, prepare_out: Callable[[Path], object] | None = None):
        self.out = Path(out_dir)
        self.prepare_out = prepare_out or _make_folder
        self.learner, self.exp, self.cfg, self.schedule = learner, exp, cfg, schedule
        self.progress = progress
        self.global_step = 0
        self.last_eval_step = -1
        self.last_reward = self.last_coverage = math.nan
        self.writer = self.bar = None

    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoints" / "last.pt"

    @property
    def policy_path(self) -> Path:
        return self.out / "policy.pt"

    def open_logs(self) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.prepare_out(self.out)
        name = f"{self.learner.name}_{Path(str(self.exp.scenario)).stem}_s{self.exp.seed}"
        self.writer = SummaryWriter(str(self.out / "tb" / name), purge_step=self.global_step or None)
        self.bar = tqdm(total=self.exp.total_steps, initial=self.global_step, unit="step", unit_scale=True,
                        disable=not self.progress, dynamic_ncols=True, desc=self.learner.name)
        self.t0, self.step0 = time.perf_counter(), self.global_step
        self.last_progress = -math.inf

    def close_logs(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.writer.close()

    def log(self, values: dict, step: int | None = None) -> None:
        """Scalars to TensorBoard at ``step`` (default: the current step); NaN and None are skipped."""
        for k, v in values.items():
            if v is not None and not (isinstance(v, float) and math.isnan(v)):
                self.writer.add_scalar(k, float(v), self.global_step if step is None else step)

    def write(self, message: str) -> None:
        (self.bar.write if self.bar is not None else print)(message)

    def episode(self, info: dict, n_agents: int, step: int) -> None:
        """A finished training episode (``info`` from ``agents.vec``): logged, and counted by the curriculum."""
        ep = info["episode"]
        self.last_reward, self.last_coverage = ep["episode_reward"] / n_agents, ep["coverage_pct"]
        self.log({f"train/{k}": ep[k] for k in EPISODE_METRICS}, step)
        self.log({"train/episode_reward_per_drone": self.last_reward}, step)
        if "reward_terms" in info:
            self.log({f"reward/{k}": info["reward_terms"][k] / n_agents for k in REWARD_TERMS}, step)
        self.schedule.record(ep)

    def advance(self, step: int) -> None:
        """Move the progress bar to ``step`` and log agent-steps/s since the run (re)started
        (at most every ``PROGRESS_EVERY_S``)."""
        now = time.perf_counter()
        if now - self.last_progress < PROGRESS_EVERY_S and step < self.exp.total_steps:
            return
        self.last_progress = now
        sps = (step - self.step0) / max(now - self.t0, 1e-9)
        self.bar.update(step - self.bar.n)
        self.bar.set_postfix(sps=f"{sps:,.0f}", reward=f"{self.last_reward:.2f}", cov=f"{self.last_coverage:.1f}")
        self.log({"charts/agent_steps_per_s": sps, "curriculum/stage": self.schedule.index}, step)

    def save(self, path: Path | None = None) -> Path:
        lr = self.learner
        extra = {**lr.state_dict(), "trainer": lr.name, "schedule": self.schedule.state_dict(),
                 "global_step": self.global_step, "stage": self.schedule.stage.name}
        return checkpoint.save(path or self.checkpoint_path, algo=lr.algo, config=flat_config(self.exp, self.cfg),
                               spec=lr.spec, models=lr.modules(), optim=lr.optimizers(), extra=extra,
                               np_rng=lr.rng)

    def save_policy(self, path: Path, step: int) -> Path:
        """The learner's actor alone, as ``policy.pt`` is (for snapshots such as BC's per-round policies)."""
        lr = self.learner
        return checkpoint.save_policy(path, algo=lr.algo, config=flat_config(self.exp, self.cfg), spec=lr.spec,
                                      actor=lr.modules()["actor"],
                                      extra={"global_step": step, "stage": self.schedule.stage.name})

    def restore(self) -> dict[str, tuple]:
        """Load ``checkpoints/last.pt`` into the learner; returns the applied setting changes."""
        path, lr = self.checkpoint_path, self.learner
        data = checkpoint.load(path)
        extra = data["extra"] if isinstance(data.get("extra"), dict) else {}
        trainer = extra.get("trainer", data["algo"])
        if trainer != lr.name or data["algo"] != lr.algo or data["spec"] != lr.spec:
            raise checkpoint.CheckpointError(f"{path}: a {trainer} run ({data['algo']} actor) for {data['spec']}, "
                                             f"not {lr.name} ({lr.algo} actor) for {lr.spec}")
        changes = config_changes(data["config"], flat_config(self.exp, self.cfg))
        refused = {k: v for k, v in changes.items() if k not in RESUMABLE_CHANGES}
        if refused:
            listed = "; ".join(f"{k}: saved {a!r}, now {b!r}" for k, (a, b) in refused.items())
            raise checkpoint.CheckpointError(f"{path}: --resume with settings that differ from the saved run "
                                             f"({listed}); start a new run (another --out) to change them")
        for name, mod in lr.modules().items():
            checkpoint.load_state(mod, data["models"], path, name)
        _restore_state(path, data, lr, self.schedule)
        self.global_step = checkpoint.spec_value(path, data, "extra", "global_step")
        return changes

    def evaluate(self, eval_recorder=None) -> dict:
        """One deterministic episode on the current stage, logged under ``eval/*``."""
        step = self.global_step

        def recorder(env):
            return eval_recorder(env, self.out / "eval", f"step_{step:09d}")

        m = evaluate(self.learner.policy(), self.schedule.stage.scenario, self.exp.eval_seed,
                     recorder if eval_recorder else None)
        self.log({f"eval/{k}": v for k, v in m.items()}, step)
        self.last_eval_step = step
        return m

    def _promote(self) -> None:
        reason = self.schedule.maybe_promote(self.global_step)
        if reason:
            self.write(f"curriculum: promoted to stage {self.schedule.index} '{self.schedule.stage.name}' "
                       f"by {reason} at step {self.global_step}")
            self.log({"curriculum/stage": self.schedule.index})
            self.restart()

    def restart(self) -> None:
        """Restart the learner's rollouts on what the schedule gives the env copies next."""
        self.learner.stop()
        self.learner.start(self.schedule.rollout_scenarios(self.exp.n_envs))

    def run(self, eval_recorder=None) -> Path:
        exp = self.exp
        next_eval, next_ckpt = _next(self.global_step, exp.eval_every), _next(self.global_step, exp.checkpoint_every)
        self.open_logs()
        try:
            self.learner.start(self.schedule.rollout_scenarios(exp.n_envs))
            while self.global_step < exp.total_steps:
                n = self.learner.iterate(self)
                self.global_step += n
                self.schedule.add_steps(n)
                self.advance(self.global_step)
                self._promote()
                if self.global_step < exp.total_steps and self.schedule.draw_due(exp.n_envs * exp.domain_episodes):
                    self.restart()
                if self.global_step >= next_eval:
                    next_eval = _next(self.global_step, exp.eval_every)
                    self.evaluate(eval_recorder)
                if self.global_step >= next_ckpt:
                    next_ckpt = _next(self.global_step, exp.checkpoint_every)
                    self.save()
            if exp.eval_every and self.last_eval_step != self.global_step:
                self.evaluate(eval_recorder)
        finally:
            self.learner.stop()
            self.close_logs()
        self.save()
        return checkpoint.export_policy(self.checkpoint_path, self.policy_path)


def _restore_state(path: Path, data: dict, learner, schedule: Schedule) -> None:
    """The optimizers, counters, curriculum and RNG of a run checkpoint into ``learner`` and ``schedule``:
    an entry that is missing or does not fit is a CheckpointError naming the file and the entry."""
    for key in ("optim", "extra", "rng"):
        if not isinstance(data.get(key), dict):
            raise checkpoint.CheckpointError(f"{path}: no '{key}' entry: not a run checkpoint (a policy file?), "
                                             "nothing to resume from")
    where = "optim"
    try:
        for name, opt in learner.optimizers().items():
            where = f"optim.{name}"
            opt.load_state_dict(data["optim"][name])
        where = "extra"
        learner.load_state_dict(data["extra"])
        schedule.load_state_dict(data["extra"]["schedule"])
        where = "rng"
        checkpoint.restore_rng(data, learner.rng)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        why = f"no entry {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {e}"
        raise checkpoint.CheckpointError(f"{path}: its {where} state does not fit this run ({why})") from None


def _make_folder(path: Path) -> None:
    path.mkdir(parents=True, exist_ok=True)


def _next(step: int, every: int) -> float:
    """The first multiple of ``every`` after ``step`` (never, for 0)."""
    return (step // every + 1) * every if every else math.inf


def train(learner_cls, exp: ExperimentConfig, cfg, out_dir: Path | str, resume: bool = False,
          progress: bool = True, eval_recorder=None, prepare_out: Callable[[Path], object] | None = None) -> Path:
    """Train ``learner_cls(exp, cfg, schedule)``; write checkpoints, logs and ``policy.pt`` under
    ``out_dir``; return the path of policy.pt. ``eval_recorder(env, folder, name)`` may attach
    recorders to each evaluation episode and return the function that finishes them.
    ``prepare_out(out_dir)`` creates the folder (default: mkdir) once the learner is built and any
    checkpoint restored, before anything is written: a caller's output-path checks go there.
    With ``exp.backend == "ray"`` Ray is started (or its address found not to answer:
    ``agents.ray_cluster.RayUnavailable``) before that, and held until the run ends."""
    torch.set_num_threads(1)
    torch.manual_seed(exp.seed)
    schedule = Schedule.from_arg(exp.scenario, exp.stage_budget, exp.curriculum_stages, exp.seed,
                                 **exp.scenario_overrides())
    run = Scaffold(out_dir, learner_cls(exp, cfg, schedule), exp, cfg, schedule, progress, prepare_out)
    if resume:
        for k, (a, b) in run.restore().items():
            print(f"resume: {k} {a!r} -> {b!r}")
    with ray_session(exp):
        return run.run(eval_recorder)

