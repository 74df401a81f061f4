"""Algorithms 1 and 2 of the paper: iterations → episodes → steps → updates.

The run's whole state sits at iteration boundaries (agent: nets, target, optimiser, RNGs,
counters; local memory D; the loop's counters; the MLflow run id) and is checkpointed there,
so a run can be resumed exactly. Episodes are reset with seeds derived from (seed, episode
number): no env RNG state has to be carried across a checkpoint.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from omegaconf import OmegaConf

from dpnlab import demos, diagnostics
from dpnlab.agents import agent_class
from dpnlab.config import Config
from dpnlab.envs import make_env, play_greedy, resolve_device, strip_seed
from dpnlab.errors import ConfigError, Diverged
from dpnlab.eval_set import evaluation_set
from dpnlab.memory import Memory
from dpnlab.metrics import check_divergence, iteration_metrics, outcome_metrics
from dpnlab.rundir import CHECKPOINT, atomic_path, kept_name
from dpnlab.seeds.group import Group
from dpnlab.seeds.precision import cpu_float_mode, resolve_precision, resolve_stack
from dpnlab.seeds.stacked import stackable

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
CHECKPOINT_KEYS = ("format", "algo", "env_id", "config", "n_actions", "run_id", "agent", "memory", "loop")


def demonstrations(cfg: Config, env: gym.Env, root: Path):
    """Algorithm 2's L demonstration transitions: a validated file, or the cached scripted demonstrator.

    Returns ``(batch, source)``: ``source`` is the file they came from (the cache file's name
    carries the hash of everything that made them: :func:`dpnlab.demos.cache_path`)."""
    meta = demos.env_meta(env, cfg.task.env_id, cfg.task.kwargs)
    if cfg.init.demo_file:
        batch = demos.load(cfg.init.demo_file, meta)
        if len(batch) < cfg.learn.demo_samples:
            log.warning("demo file %s holds %d transitions < learn.demo_samples=%d: using all of them",
                        cfg.init.demo_file, len(batch), cfg.learn.demo_samples)
        return batch.index(torch.arange(min(len(batch), cfg.learn.demo_samples))), str(cfg.init.demo_file)
    path = demos.cache_path(root, meta, cfg.learn.demo_samples, cfg.learn.steps, cfg.seed,
                            demos.generator_key(env))
    if path.is_file():
        return demos.load(path, meta), str(path)
    batch = demos.record(env, cfg.learn.demo_samples, cfg.learn.steps, cfg.seed)
    demos.save(path, batch, meta)
    return batch, str(path)


@dataclass
class LoopState:
    """The loop's own counters (the rest of the state is the agent's and the memory's)."""
    iteration: int = 0          # completed iterations
    samples: int = 0            # env transitions collected by the learner (demos not counted)
    episodes: int = 0           # training episodes started
    best_eval: float = -math.inf
    history: list = field(default_factory=list)   # per-iteration metric dicts (for the summary)


class Run:
    """One training run: env, agent, memory and loop state, advanced one iteration at a time."""

    def __init__(self, cfg: Config, root: Path):
        self.cfg, self.root = cfg, root
        torch.set_num_threads(cfg.threads)
        cpu_float_mode(cfg.flush_denormal)   # before the first parallel op: OpenMP's threads inherit it
        self.device = resolve_device(cfg.device)
        self.env = make_env(cfg)
        obs_shape = tuple(self.env.observation_space.shape)
        self.n_actions = int(self.env.action_space.n)
        self.demo_batch, self.demo_source = (demonstrations(cfg, self.env, root) if cfg.init.name == "demo"
                                             else (None, None))
        Agent = agent_class(cfg.algo.family)
        self.agent = Agent(cfg, obs_shape, self.n_actions, self.device, cfg.total_steps)
        if self.agent.has_value and cfg.learn.eval_set > 0:   # Fig. 7 on common ground (dpnlab.eval_set)
            self.agent.eval_set = evaluation_set(self.env, cfg.task.env_id, cfg.task.kwargs, cfg.learn.eval_set,
                                                 cfg.learn.steps, root).to(self.device)
        self.update_log: list[dict[str, float]] = []   # the last iteration's per-target-update diagnostics
        dqn_schedule = cfg.learn.update_every == "step"
        capacity = min(cfg.algo.replay, cfg.total_steps + cfg.learn.demo_samples) if dqn_schedule else cfg.learn.memory
        self.memory = Memory(max(capacity, cfg.learn.batch_size), obs_shape)
        self.state = LoopState()
        self.init_loss = math.nan
        self.precision = self._precision()
        self._before = copy.deepcopy(self.agent.net)   # own storage (the net's may become a view of a stack)
        self._group = None

    def _precision(self) -> str:
        """``learn.precision`` for this run: bf16 needs the stacked update (dpnlab.seeds.stacked.stackable)."""
        wanted = self.cfg.learn.precision
        if stackable(self.agent, self.cfg):
            if wanted == "bf16":   # a contradiction between the keys is reported before the hardware is asked
                resolve_stack(self.cfg.learn.stack, self.device, "bf16")
            precision = resolve_precision(wanted, self.device)
            resolve_stack(self.cfg.learn.stack, self.device, precision)   # a contradiction fails here, before any run
            return precision
        if wanted == "bf16":
            raise ConfigError(f"learn.precision: bf16 runs in Algorithm 1's stacked update; algo={self.cfg.algo.name} "
                              f"with learn.update_every={self.cfg.learn.update_every} has none (use fp32)")
        return "fp32"

    # ------------------------------------------------------------------ Algorithms 1 and 2
    # A run is a group of one seed (dpnlab.seeds.group): the same lockstep code trains S seeds.
    @property
    def group(self):
        """This run alone as a :class:`dpnlab.seeds.group.Group` (made once: it holds the env stepper)."""
        if self._group is None:
            self._group = Group([self], precision=self.precision)
        return self._group

    def initialise(self) -> None:
        """Load the L demonstrations into D and run UpdatePNetwork(θ, θ⁻, D, K) (Algorithm 2)."""
        diverged = self.group.initialise()
        if diverged:
            raise diverged[0]

    def run_episode(self, seed: int, greedy: bool, learn: bool, timers: dict) -> float:
        """One episode of at most T steps; returns its mean step reward. ``learn``: store and train."""
        out = self.group.episodes([0], [seed], greedy, learn, {0: timers})[0]
        if "diverged" in timers:
            raise timers.pop("diverged")
        return out

    def iteration(self, progress=None) -> dict[str, float]:
        """One iteration: M episodes (updating per episode/step/iteration), one greedy eval, metrics.

        Raises :class:`Diverged` (with the iteration number) when learning blows up."""
        out = self.group.iteration(progress)[0]
        if isinstance(out, Diverged):
            raise out
        return out

    def begin_iteration(self) -> None:
        """Before an iteration's first episode: the net to measure it against, a fresh Eq. 18 log."""
        self._before.load_state_dict(self.agent.net.state_dict())
        self.agent.backup_errors.clear()

    def end_iteration(self, rewards: list[float], evals: list[float], timers: dict, eval_timers: dict) -> dict:
        """The iteration's metrics (raises :class:`Diverged` when they blow up); counters advanced."""
        cfg, st = self.cfg, self.state
        losses = [x for x in timers["losses"] if x is not None and not math.isnan(x)]
        metrics = {"train/avg_reward": float(np.mean(rewards)), "eval/avg_reward": float(np.mean(evals)),
                   "loss": float(np.mean(losses)) if losses else math.nan,
                   "time/env_s": timers["env"], "time/update_s": timers["update"],
                   "time/eval_env_s": eval_timers["env"],   # the greedy evaluation's env steps
                   **outcome_metrics("train", timers.get("outcomes", [])),
                   **outcome_metrics("eval", eval_timers.get("outcomes", [])),
                   **iteration_metrics(self.agent, self._before, self.memory, cfg.learn.memory)}
        if self.cfg.algo.family == "dqn":
            metrics["epsilon"] = self.agent.epsilon()
        self.update_log = list(getattr(self.agent, "subproblems", []))
        if self.update_log:
            self.agent.subproblems.clear()
            metrics.update(diagnostics.iteration_means(self.update_log))
        if timers["unstable"] + eval_timers["unstable"]:
            metrics["unstable_episodes"] = float(timers["unstable"] + eval_timers["unstable"])
        check_divergence(metrics, cfg.learn.diverge_above)
        st.iteration += 1
        st.best_eval = max(st.best_eval, metrics["eval/avg_reward"])
        # the per-target-update diagnostics too: a resume after a kill before the metric write logs both
        st.history.append({"step": st.samples, **metrics, "updates": self.update_metrics()})
        return metrics

    def update_metrics(self) -> list[tuple[int, dict[str, float]]]:
        """The last iteration's diagnostics per target update as (MLflow step = the target
        update's index, ``update/<name>`` metrics): :mod:`dpnlab.diagnostics`."""
        return [(int(r["index"]), {diagnostics.PREFIX + k: v for k, v in r.items() if k != "index"})
                for r in self.update_log]

    def greedy_frames(self) -> list[np.ndarray]:
        """Frames (render_mode rgb_array) of one greedy episode, reset frame first, for the
        rollout strip (Figs. 8, 10)."""
        return play_greedy(self.cfg, self.agent, strip_seed(self.cfg)).frames

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self, run_id: str | None) -> dict:
        return {"format": CHECKPOINT_FORMAT, "algo": self.cfg.algo.name, "env_id": self.cfg.task.env_id,
                "config": OmegaConf.to_container(OmegaConf.structured(self.cfg)),
                "n_actions": self.n_actions, "task": self.cfg.task.kwargs, "run_id": run_id,
                "agent": _own(self.agent.state_dict()), "memory": self.memory.state_dict(),
                "loop": self.state.__dict__.copy(), "init_loss": self.init_loss,
                "torch_rng": torch.get_rng_state()}

    def save_checkpoint(self, path: Path, run_id: str | None) -> Path:
        """Atomic: written to a temp file in the same folder, then renamed over the old one.
        With ``keep_checkpoints`` the file of a completed iteration i is also kept as
        ``checkpoint-<i>.pt`` (:func:`keep_copy`), for ``branch=`` to start from any iteration."""
        with atomic_path(path, suffix=".pt.tmp") as tmp:
            torch.save(self.state_dict(run_id), tmp)
        if self.cfg.keep_checkpoints and self.state.iteration > 0:
            keep_copy(path, self.state.iteration)
        return path

    def load_checkpoint(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        self.memory.load_state_dict(state["memory"])
        self.state = LoopState(**state["loop"])
        self.init_loss = state["init_loss"]
        torch.set_rng_state(state["torch_rng"])


def keep_copy(path: Path, iteration: int) -> Path:
    """``checkpoint-<iteration>.pt`` beside ``path``, the same bytes, whole or not at all.

    A hard link costs no copy: the next checkpoint is written to a new file renamed over
    ``path``, so the link keeps this iteration's inode. Made under a temp name and renamed
    (a re-made iteration after a resume replaces its file); where links are not supported,
    a copy under the temp name. A copy the disk ran out under raises as the checkpoint's
    write does (:func:`dpnlab.jobs.tracked_run.save_checkpoint`)."""
    kept = path.with_name(kept_name(iteration))
    tmp = path.with_name(f"tmpkeep{iteration}.pt.tmp")   # a kill's leftover: removed as the run starts
    tmp.unlink(missing_ok=True)
    try:
        try:
            os.link(path, tmp)
        except OSError:   # a file system without hard links
            shutil.copyfile(path, tmp)
        os.replace(tmp, kept)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return kept


def _own(state):
    """Tensors with storage of their own: in a group the nets' parameters are views of the S
    seeds' stacked tensors, and ``torch.save`` of a view writes its whole storage."""
    if isinstance(state, torch.Tensor):
        return state.clone() if state.untyped_storage().nbytes() > state.nbytes else state
    if isinstance(state, dict):
        return {k: _own(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(_own(v) for v in state)
    return state


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint file written by :meth:`Run.save_checkpoint`, or ConfigError naming it.

    ``weights_only=True``: a checkpoint holds tensors and plain data only, so a file from
    elsewhere cannot run code on load.
    """
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT
    if not p.is_file():
        raise ConfigError(f"resume: no checkpoint at {p}")
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, random bytes, pickle of something else
        raise ConfigError(f"checkpoint {p}: truncated or corrupt ({type(err).__name__})") from None
    if not isinstance(state, dict) or any(k not in state for k in CHECKPOINT_KEYS):
        raise ConfigError(f"checkpoint {p}: not a dpnlab checkpoint (missing fields)")
    if state["format"] != CHECKPOINT_FORMAT:
        raise ConfigError(f"checkpoint {p}: format {state['format']}, this dpnlab reads {CHECKPOINT_FORMAT}")
    state["path"] = str(p)
    return state
