"""Algorithm 1 for S seeds of one configuration at once (``seeds=[...]``; one seed is S = 1).

A :class:`Group` holds S :class:`dpnlab.seed_run.Run` objects — each seed keeps its own env,
memory D, agent (nets, optimiser state, RNG streams), counters and, in ``dpnlab train``, its
own MLflow run and checkpoint — and advances them together, one iteration at a time:

* the S envs step in lockstep (:class:`dpnlab.seeds.envs.SeedEnvs`: in-process, or one worker
  process per env for the slow cloth tasks), each agent acting on its own observation;
* every UpdatePNetwork runs for all seeds in one stacked pass (:class:`dpnlab.seeds.stacked.StackedAgents`)
  when the agents allow it (DQN/DPN families under Algorithm 1's schedules) and ``learn.stack``
  asks for it (``auto``: on CUDA and for bf16; on a CPU in fp32 seed by seed, which measured
  faster: :func:`dpnlab.seeds.precision.resolve_stack`), else seed by seed — on a CPU with two or
  more threads given to the job, ``learn.parallel_seeds`` seeds at once, each in a thread of
  its own with one torch thread (:class:`dpnlab.seeds.threads.SeedThreads`; one thread per update
  does more work per core than two: :func:`dpnlab.seeds.precision.resolve_parallel`).

Each seed sees exactly what it would see alone: the same episode seeds
(:func:`dpnlab.envs.episode_seed` of its own seed), the same order of its RNG draws, the same
updates (``tests/test_group.py`` checks a 2-seed group against two single runs; a seed updated
in a thread of its own computes as a run with ``threads=1`` does). A seed that
diverges is reported and dropped; the others go on (``Group.iteration`` returns the
:class:`~dpnlab.metrics.Diverged` for it instead of metrics).

``time/env_s`` and ``time/update_s`` of a seed in a group are the group's wall time for that
phase divided among the seeds that took part: they add up to the process's time.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch

from dpnlab.config import Config
from dpnlab.envs import episode_seed, make_env
from dpnlab.errors import Diverged
from dpnlab.memory import Batch, Memory
from dpnlab.metrics import episode_outcome
from dpnlab.seeds.envs import SeedEnvs, wants_processes
from dpnlab.seeds.precision import resolve_parallel, resolve_stack
from dpnlab.seeds.stacked import StackedAgents, stackable
from dpnlab.seeds.threads import SeedThreads

log = logging.getLogger(__name__)


class SeedRunShape(Protocol):
    """What the group needs of a seed: a :class:`dpnlab.seed_run.Run` (the seed run sits above the group,
    which knows a run only by this shape, so the two never import each other)."""

    cfg: Config
    device: torch.device
    env: gym.Env
    agent: Any                  # an agent of dpnlab.agents
    memory: Memory
    state: Any                  # dpnlab.seed_run.LoopState
    demo_batch: Batch | None
    init_loss: float

    def begin_iteration(self) -> None: ...

    def end_iteration(self, rewards: list[float], evals: list[float], timers: dict, eval_timers: dict) -> dict: ...

Outcome = dict[str, float] | Diverged


def new_timers() -> dict:
    """A seed's accumulators for one phase (training episodes, or the greedy evaluation):
    seconds, losses, unstable episodes, and each finished episode's outcome (its last step)."""
    return {"env": 0.0, "update": 0.0, "losses": [], "unstable": 0, "outcomes": []}


class Group:
    """S runs of one configuration (different seeds) advanced together."""

    def __init__(self, runs: Sequence[SeedRunShape], precision: str = "fp32", processes: bool | None = None):
        self.runs = list(runs)
        self.S = len(self.runs)
        self.cfg = self.runs[0].cfg               # what the seeds share (their own cfg differs in seed only)
        self.alive = [True] * self.S
        self.precision = precision
        self.stacked = None
        stack = resolve_stack(self.cfg.learn.stack, self.runs[0].device, precision)
        if all(stackable(r.agent, r.cfg) for r in self.runs) and stack != "off" and (self.S > 1 or precision != "fp32"):
            self.stacked = StackedAgents([r.agent for r in self.runs], precision=precision, forward=stack)
        elif precision != "fp32":
            raise ValueError("precision: bf16 runs in the stacked Algorithm-1 update only")
        workers = resolve_parallel(self.cfg.learn.parallel_seeds, self.runs[0].device, self.S,
                                   self.cfg.threads, self.stacked is not None)
        self.threads = SeedThreads(workers) if workers > 1 else None
        if processes is None:
            processes = self.S > 1 and wants_processes(self.runs[0].env)
        if processes:
            fns: list[Callable] = [functools.partial(make_env, r.cfg) for r in self.runs]
        else:
            fns = [(lambda env=r.env: env) for r in self.runs]
        self.envs = SeedEnvs(fns, processes=processes)
        if processes:   # each seed steps its own worker's env: the one built here (for the spaces and
            for r in self.runs:   # the demonstrations) would hold its simulation and EGL context for nothing
                r.env.close()

    def close(self) -> None:
        self.envs.close()
        if self.threads is not None:
            self.threads.close()

    def each(self, idx: list[int], fn: Callable[[int], Any]) -> tuple[dict[int, Any], dict[int, Diverged]]:
        """``fn(i)`` for every seed ``i`` of ``idx``: one after another, or side by side in
        :class:`SeedThreads`. Seed → result, and seed → its :class:`Diverged`; any other error is
        raised (the first seed's, after every seed has ended)."""
        def guarded(i: int) -> tuple[Any, Diverged | None]:
            try:
                return fn(i), None
            except Diverged as err:
                return None, err
        if self.threads is None or len(idx) < 2:
            outs = [guarded(i) for i in idx]
        else:
            futures = self.threads.map([functools.partial(guarded, i) for i in idx])
            errors = [f.exception() for f in futures]   # waits for all: no seed is left mid-update
            for err in errors:
                if err is not None:
                    raise err
            outs = [f.result() for f in futures]
        results = {i: r for i, (r, err) in zip(idx, outs) if err is None}
        return results, {i: err for i, (_, err) in zip(idx, outs) if err is not None}

    def live(self) -> list[int]:
        return [i for i in range(self.S) if self.alive[i]]

    def drop(self, i: int) -> None:
        """Seed ``i`` diverged: no more episodes or updates for it."""
        self.alive[i] = False
        if self.stacked is not None:
            self.stacked.stop(i)

    # ------------------------------------------------------------------ episodes
    def episodes(self, idx: list[int], seeds: list[int], greedy: bool, learn: bool,
                 timers: dict[int, dict]) -> dict[int, float]:
        """One episode (≤ T steps) of each seed in ``idx``, in lockstep; mean step reward per seed.

        ``learn``: store the transitions (and, under DQN's per-step schedule, take its gradient
        step). A seed whose acting or per-step update diverges ends its episode and is reported
        through ``timers[i]["diverged"]``; the others go on. Each episode's outcome (its last
        step's reward and the env's outcome measures) is appended to ``timers[i]["outcomes"]``
        when ``timers[i]`` has that list. Envs of seeds not in ``idx`` are not touched."""
        cfg = self.cfg
        all_seeds: list[int | None] = [None] * self.S
        for i, s in zip(idx, seeds):
            all_seeds[i] = s
        before = self.envs.seconds
        obs = self.envs.reset(all_seeds)
        self._charge_env(idx, timers, before)
        running = set(idx)
        total = {i: 0.0 for i in idx}
        steps = {i: 0 for i in idx}
        for _ in range(cfg.learn.steps):
            if not running:
                break
            actions: list[int | None] = [None] * self.S
            for i in sorted(running):
                try:
                    actions[i] = self.runs[i].agent.act(obs[i], greedy=greedy)
                except Diverged as err:   # e.g. exp(η·A) overflowed on a state not in D
                    timers[i]["diverged"] = err
                    running.discard(i)
            before = self.envs.seconds
            results = self.envs.step(actions)
            self._charge_env(sorted(running), timers, before)
            for i in sorted(running):
                nobs, r, term, trunc, info = results[i]
                total[i] += float(r)
                steps[i] += 1
                if learn and not self._record(i, obs[i], actions[i], r, nobs, term, timers[i]):
                    term = True    # diverged in a per-step update: the episode ends here
                if info.get("unstable"):
                    log.warning("simulation went unstable (episode truncated): %s", info.get("unstable_reason", ""))
                    timers[i]["unstable"] += 1
                obs[i] = nobs
                if term or trunc:
                    running.discard(i)
                    if "outcomes" in timers[i] and "diverged" not in timers[i]:
                        timers[i]["outcomes"].append(episode_outcome(r, info))
        return {i: total[i] / max(steps[i], 1) for i in idx}

    def _charge_env(self, idx: list[int], timers: dict[int, dict], before: float) -> None:
        share = (self.envs.seconds - before) / max(len(idx), 1)
        for i in idx:
            timers[i]["env"] += share

    def _record(self, i: int, obs, action: int, reward: float, nobs, term: bool, timers: dict) -> bool:
        """Store one transition of seed ``i`` (and take DQN's per-step update); False if it diverged."""
        run = self.runs[i]
        run.memory.add(obs, action, reward, nobs, term)
        run.agent.observe()
        run.state.samples += 1
        if run.cfg.learn.update_every != "step":
            return True
        t0 = time.perf_counter()
        try:
            loss = run.agent.learn_step(run.memory)
        except Diverged as err:
            timers["diverged"] = err
            return False
        finally:
            timers["update"] += time.perf_counter() - t0
        if loss is not None:
            timers["losses"].append(loss)
        return True

    # ------------------------------------------------------------------ updates
    def update(self, idx: list[int], n_updates: int, timers: dict[int, dict]) -> dict[int, Diverged]:
        """UpdatePNetwork(θ, θ⁻, D, N) for the seeds in ``idx``: stacked, or one after another."""
        if not idx:
            return {}
        t0 = time.perf_counter()
        losses, diverged = self._update(idx, n_updates)
        share = (time.perf_counter() - t0) / len(idx)
        for i in idx:
            timers[i]["update"] += share
            if i in losses:
                timers[i]["losses"].append(losses[i])
        return diverged

    def _update(self, idx: list[int], n_updates: int) -> tuple[dict[int, float], dict[int, Diverged]]:
        losses: dict[int, float] = {}
        diverged: dict[int, Diverged] = {}
        if self.stacked is None:
            return self.each(idx, lambda i: self.runs[i].agent.update(self.runs[i].memory, n_updates))
        by_size: dict[int, list[int]] = {}
        for i in idx:   # equal |D| in one pass; sizes differ only when an episode was cut short
            by_size.setdefault(len(self.runs[i].memory), []).append(i)
        for members in by_size.values():
            res = self.stacked.update([self.runs[i].memory if i in members else None for i in range(self.S)],
                                      n_updates)
            for i in members:
                losses[i] = res.losses[i]
            diverged.update(res.diverged)
        return losses, diverged

    def initialise(self, idx: list[int] | None = None) -> dict[int, Diverged]:
        """Algorithm 2 for the seeds ``idx`` (default: every live seed with demonstrations):
        D ← demos, UpdatePNetwork(θ, θ⁻, D, K). Returns the seeds that diverged doing it."""
        if idx is None:
            idx = [i for i in self.live() if self.runs[i].demo_batch is not None]
        if not idx:
            return {}
        for i in idx:
            self.runs[i].memory.extend(self.runs[i].demo_batch)
        if self.cfg.learn.init_updates <= 0:
            return {}
        if self.stacked is None:
            losses, diverged = self.each(idx, lambda i: self.runs[i].agent.initialise(self.runs[i].memory,
                                                                                       self.cfg.learn.init_updates))
            for i, loss in losses.items():
                self.runs[i].init_loss = loss
            return diverged
        losses, diverged = self._update(idx, self.cfg.learn.init_updates)
        for i in idx:
            if i not in diverged:
                self.runs[i].init_loss = losses[i]
                self.runs[i].agent.initialised()
        return diverged

    # ------------------------------------------------------------------ Algorithm 1
    def iteration(self, progress=None) -> dict[int, Outcome]:
        """One iteration of every live seed: M episodes (updating per episode/step/iteration),
        the greedy evaluation, the metrics. Seed index → its metrics, or its :class:`Diverged`
        (numbered with the iteration it happened in)."""
        cfg = self.cfg
        idx = self.live()
        timers = {i: new_timers() for i in idx}
        failed: dict[int, Diverged] = {}
        for i in idx:
            self.runs[i].begin_iteration()
        rewards: dict[int, list[float]] = {i: [] for i in idx}

        def going(phase: dict[int, dict] = timers) -> list[int]:
            for i in phase:
                if "diverged" in phase[i] and i not in failed:
                    failed[i] = phase[i]["diverged"]
            return [i for i in idx if i not in failed]

        for m in range(cfg.learn.episodes):
            now = going()
            res = self.episodes(now, [episode_seed(self.runs[i].cfg.seed, 0, self.runs[i].state.episodes) for i in now],
                                False, True, timers)
            for i in now:
                rewards[i].append(res[i])
                self.runs[i].state.episodes += 1
            if cfg.learn.update_every == "episode":
                failed.update(self.update(going(), cfg.learn.target_updates, timers))
            if progress and now:
                progress.episode(m, float(np.mean([res[i] for i in now])))
        if cfg.learn.update_every == "iteration":
            failed.update(self.update(going(), cfg.learn.target_updates, timers))
        now = going()
        eval_timers = {i: new_timers() for i in now}
        evals: dict[int, list[float]] = {i: [] for i in now}
        for k in range(cfg.learn.eval_episodes):
            now = going(eval_timers)   # a seed that diverged while acting greedily acts no more
            res = self.episodes(now, [episode_seed(self.runs[i].cfg.seed, 1,
                                                   self.runs[i].state.iteration * cfg.learn.eval_episodes + k)
                                      for i in now], True, False, eval_timers)
            for i in now:
                evals[i].append(res[i])
        going(eval_timers)
        # the metrics' passes over D, side by side like the updates
        metrics, bad = self.each([i for i in idx if i not in failed],
                                 lambda i: self.runs[i].end_iteration(rewards[i], evals[i], timers[i], eval_timers[i]))
        out: dict[int, Outcome] = {i: failed.get(i) or bad.get(i) or metrics[i] for i in idx}
        for i, res in out.items():
            if isinstance(res, Diverged):
                res.iteration = res.iteration or self.runs[i].state.iteration + 1
                self.drop(i)
        return out

    def export_state(self) -> None:
        """Before a checkpoint: the stacked optimiser's state back into each agent's optimiser."""
        if self.stacked is not None:
            self.stacked.export_optimizer_state()
