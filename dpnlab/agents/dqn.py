"""DQN and Dueling DQN (Mnih et al. 2015; Wang et al. 2016), the paper's baselines (Eq. 4).

Read top to bottom: acting (ε-greedy) first, then learning. Learning comes in two schedules,
both here so that :class:`dpnlab.agents.dpn.Agent` can inherit them unchanged:

* :meth:`Agent.learn_step` — one gradient step per env step on a minibatch of the global
  replay, target copy every ``algo.target_every`` env steps (classic DQN);
* :meth:`Agent.update` — ``UpdatePNetwork(θ, θ⁻, D, N)`` of the paper's Algorithm 1:
  N sub-problems, each U epochs over D against a fixed θ⁻, then θ⁻ ← θ. The schedule is
  :func:`dpnlab.agents.schedule.update_p_network`, shared with the stacked seeds; this
  agent's passes over D are :class:`SeedLearner`'s.

The only thing DPN changes is :meth:`teaching_signal` (and the policy read from the net).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from dpnlab import diagnostics, targets
from dpnlab.agents import schedule
from dpnlab.errors import Diverged
from dpnlab.memory import Batch, Memory
from dpnlab.metrics import backup_error
from dpnlab.nets import ImageNet

SIGNAL_CHUNK = 512  # rows per no-grad forward pass when computing the signals for all of D


def make_adam(params, lr: float, device: torch.device) -> torch.optim.Adam:
    """Adam, fused on CPU and CUDA: one kernel over every tensor instead of ~10 elementwise ops each.

    At batch 32 the Nature CNN's step is bound by passes over its 1.7 M (DDPN: 3.3 M)
    parameters, and unfused Adam was a third of it (torch profiler, 2 threads): fused Adam
    made a DDPN step 1.49× faster, DPN 1.16× (bench/bench_update.py); the maths is the same
    (parameters equal to ≈ 5e-7 after an update)."""
    return torch.optim.Adam(params, lr=lr, fused=device.type in ("cpu", "cuda"))


class Agent:
    """DQN: ε-greedy acting on Q(s,·;θ), targets r + γ max Q(s',·;θ⁻)."""

    head = "q"
    has_value = True   # a value function to measure the Bellman error of (supervised/random: none)

    def __init__(self, cfg: Any, obs_shape: tuple[int, int, int], n_actions: int,
                 device: torch.device, total_steps: int):
        self.algo, self.learn, self.eta = cfg.algo, cfg.learn, float(cfg.eta)
        self.n_actions, self.device, self.total_steps = n_actions, device, max(1, total_steps)
        head = ("dueling_" if self.algo.dueling else "") + self.head
        torch.manual_seed(cfg.seed)
        self.net = ImageNet(obs_shape, n_actions, head, self.eta).to(device)
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        if self.learn.optimizer == "adam":
            self.optim = make_adam(self.net.parameters(), self.learn.lr, device)
        else:  # rmsprop as in Nature DQN
            self.optim = torch.optim.RMSprop(self.net.parameters(), lr=self.learn.lr, alpha=0.95, eps=0.01)
        self.gen = torch.Generator().manual_seed(cfg.seed)       # minibatch shuffles
        self.rng = np.random.default_rng(cfg.seed + 1)           # action sampling
        self.env_steps = 0      # transitions observed (drives ε)
        self.grad_steps = 0
        self.epsilon_offset = 0  # env steps credited to the ε schedule by a prior-policy init
        self.backup_errors: list[float] = []   # Eq. 18 per target update, since the loop last cleared it
        self.backup_window = int(cfg.learn.memory)   # D for the per-step schedule: the newest E transitions
        self.subproblems: list[dict[str, float]] = []   # dpnlab.diagnostics per target update, drained by the loop
        self.target_updates = 0   # θ⁻ ← θ copies since the learner started (the diagnostics' MLflow step)
        self.eval_set: Batch | None = None   # the task's fixed evaluation set (dpnlab.eval_set), set by the loop
        self._grad_norms: list[torch.Tensor] = []   # since the last target update
        self._step_losses: list[float] = []         # per-step schedule: minibatch losses since the last copy

    # ----------------------------------------------------------------- acting (policy)
    def epsilon(self) -> float:
        """Linear from ε_start to ε_end over ``epsilon_fraction`` of the run's sample budget."""
        frac = min(1.0, (self.env_steps + self.epsilon_offset) / (self.algo.epsilon_fraction * self.total_steps))
        return self.algo.epsilon_start + frac * (self.algo.epsilon_end - self.algo.epsilon_start)

    @torch.no_grad()
    def outputs(self, obs: torch.Tensor, net: torch.nn.Module | None = None) -> torch.Tensor:
        """Network outputs (Q or P) for a uint8 batch, computed in chunks without gradients."""
        net = net or self.net
        return torch.cat([net(chunk.to(self.device)) for chunk in obs.split(SIGNAL_CHUNK)])

    def policy_probs(self, out: torch.Tensor) -> torch.Tensor:
        """The acting policy's action distribution given the net's outputs (ε-greedy here)."""
        eps = self.epsilon()
        greedy = F.one_hot(out.argmax(-1), self.n_actions).float()
        return eps / self.n_actions + (1.0 - eps) * greedy

    def state_value(self, out: torch.Tensor) -> torch.Tensor:
        """V(s) = E_π Q(s,a) under the acting policy (the paper's Bellman-error definition)."""
        return (self.policy_probs(out) * out).sum(-1)

    def act(self, obs: np.ndarray, greedy: bool = False) -> int:
        if not greedy and self.rng.random() < self.epsilon():
            return int(self.rng.integers(self.n_actions))
        out = self.outputs(torch.from_numpy(np.asarray(obs))[None])
        return int(out.argmax(-1)[0])

    # ----------------------------------------------------------------- learning
    @torch.no_grad()
    def teaching_signal(self, batch: Batch, out: torch.Tensor | None = None,
                        next_out: torch.Tensor | None = None) -> torch.Tensor:
        """Eq. 4: y = r + γ·max_a' Q(s',a';θ⁻) (no bootstrap from terminal states).

        ``out``/``next_out``: θ⁻'s outputs on the batch's states / next states where the caller
        has them already (:meth:`update`); computed here otherwise. DQN needs only the latter."""
        q_next = self.outputs(batch.next_obs, self.target) if next_out is None else next_out
        return targets.dqn_signal(q_next, batch.rewards.to(self.device), batch.terminated.to(self.device),
                                  self.learn.gamma)

    def loss(self, pred: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if getattr(self.algo, "loss", "mse") == "huber":
            return F.smooth_l1_loss(pred, y)
        return F.mse_loss(pred, y)

    def descend(self, batch: Batch, y: torch.Tensor) -> torch.Tensor:
        """One gradient step on (y − P̂(s,a;θ))²; returns the detached loss."""
        pred = self.net(batch.obs.to(self.device)).gather(1, batch.actions.to(self.device)[:, None])[:, 0]
        loss = self.loss(pred, y)
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self._grad_norms.append(self._clip_grads())
        self.optim.step()
        self.grad_steps += 1
        return loss.detach()

    def _clip_grads(self) -> torch.Tensor:
        """The step's total gradient norm (a runaway diagnostic), clipped to ``learn.grad_clip``
        when that is set (> 0): one of the stabilisers the runaway is tested against."""
        params = [p for p in self.net.parameters() if p.grad is not None]
        norm = torch.nn.utils.get_total_norm([p.grad for p in params])
        if self.learn.grad_clip > 0:
            torch.nn.utils.clip_grads_with_norm_(params, self.learn.grad_clip, norm)
        return norm.detach()

    def sync_target(self) -> None:
        self.target.load_state_dict(self.net.state_dict())

    @torch.no_grad()
    def measured_outputs(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """θ's outputs on ``obs`` and any head-specific diagnostics of the same pass (none here)."""
        return self.outputs(obs), {}

    def end_subproblem(self, data: Batch, out_s: torch.Tensor | None = None, out_next: torch.Tensor | None = None,
                       stats: dict | None = None, extra: dict | None = None) -> None:
        """θ⁻ ← θ, after measuring the sub-problem that ends here: Eq. 18 on D (``bellman_error``,
        :func:`backup_error`), on the fixed evaluation set, and the runaway diagnostics
        (:mod:`dpnlab.diagnostics`), all from θ's outputs ``out_s`` on D and θ⁻'s ``out_next`` on
        its next states where the caller has them. One path for every schedule and the stack."""
        if out_s is None:
            out_s, extra = self.measured_outputs(data.obs)
        record: dict = dict(stats or {})
        record.update(extra or {})
        record.update(diagnostics.on_memory(self, data, out_s))
        if self._grad_norms:
            record["grad_norm"] = torch.stack(self._grad_norms).mean()
            self._grad_norms.clear()
        if self.eval_set is not None:
            record.update(diagnostics.fixed_set_error(self, self.eval_set))
        be = backup_error(self, self.target, data, out_s, out_next)
        self.backup_errors.append(be)
        record["bellman_error"], record["samples"] = be, self.env_steps
        self.sync_target()
        self.target_updates += 1
        self.subproblems.append({"index": self.target_updates, **diagnostics.read(record)})

    def observe(self, n: int = 1) -> None:
        self.env_steps += n

    def learn_step(self, memory: Memory) -> float | None:
        """Classic DQN schedule: one minibatch step per env step once a minibatch is stored,
        θ⁻ ← θ every ``algo.target_every`` env steps (also before the first minibatch: a copy
        that is due is never skipped, so each iteration of M·T samples has its backup error)."""
        loss = None
        if len(memory) >= self.learn.batch_size:
            batch = memory.sample(self.learn.batch_size, self.gen)
            loss = float(self.descend(batch, self.teaching_signal(batch)))
            if not math.isfinite(loss):
                raise Diverged(f"non-finite loss ({loss}) at gradient step {self.grad_steps}")
        if loss is not None:
            self._step_losses.append(loss)
        if self.env_steps % self.algo.target_every == 0:
            losses = self._step_losses
            steps = {"loss_first": losses[0], "loss_last": losses[-1]} if losses else {}
            self._step_losses = []
            self.end_subproblem(memory.all(newest=self.backup_window), stats=steps)
        return loss

    def update(self, memory: Memory, n_updates: int, precompute: bool = True) -> float:
        """UpdatePNetwork(θ, θ⁻, D, N) (Algorithm 1); returns the mean minibatch loss.

        ``precompute=False`` recomputes the signals per minibatch (the same numbers: a check).
        A non-finite epoch loss raises :class:`Diverged` before θ⁻ ← θ.
        """
        result = schedule.update_p_network(SeedLearner(self, memory, precompute), n_updates, self.learn)
        if result.diverged:
            raise result.diverged[0]
        return result.losses[0]

    def initialise(self, memory: Memory, n_updates: int) -> float:
        """Algorithm 2's prior-policy initialisation: UpdatePNetwork on the demonstrations in D.

        After it, ε does not restart at ε_start: the initialised Q *is* the prior policy the
        demonstrations were for, and acting uniformly at random for the first half of the
        budget would throw it away (DPN likewise acts on its initialised softmax(ηP)). The
        schedule is advanced to its end, so DQN acts ε_end-greedily from the start.
        """
        loss = self.update(memory, n_updates)
        self.initialised()
        return loss

    def initialised(self) -> None:
        """After the initialising UpdatePNetwork (here, or stacked in a group): ε to its end."""
        self.epsilon_offset = int(math.ceil(self.algo.epsilon_fraction * self.total_steps))
        self.backup_errors.clear()   # the demonstrations' backups are not the learner's
        self.subproblems.clear()
        self.target_updates = 0

    # ----------------------------------------------------------------- state (checkpoints)
    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "target": self.target.state_dict(),
                "optim": self.optim.state_dict(), "gen": self.gen.get_state(),
                "rng": self.rng.bit_generator.state, "env_steps": self.env_steps,
                "grad_steps": self.grad_steps, "epsilon_offset": self.epsilon_offset,
                "target_updates": self.target_updates}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.target.load_state_dict(state["target"])
        self.optim.load_state_dict(state["optim"])
        self.gen.set_state(state["gen"])
        self.rng.bit_generator.state = state["rng"]
        self.env_steps, self.grad_steps = int(state["env_steps"]), int(state["grad_steps"])
        self.epsilon_offset = int(state.get("epsilon_offset", 0))
        self.target_updates = int(state.get("target_updates", 0))


class SeedLearner:
    """One agent as :func:`dpnlab.agents.schedule.update_p_network`'s learner (S = 1).

    θ⁻ is fixed within a sub-problem, so the teaching signals for all of D are computed once
    per target update (``precompute``): the same maths as recomputing them per minibatch, at a
    fraction of the forward passes (bench/bench_update.py). θ⁻'s passes over D serve the
    signals and Eq. 18's backup alike, and θ's pass at a sub-problem's end is the next θ⁻'s:
    2 passes over D per target update instead of 4 (DPN), the same numbers (tests/test_agents.py).
    """

    def __init__(self, agent: Agent, memory: Memory, precompute: bool = True):
        self.agent, self.precompute = agent, precompute
        self.data = memory.all().to(agent.device)   # D on the device for the whole update: one copy
        self.gens, self.device, self.size = [agent.gen], agent.device, len(self.data)
        self.out_s: torch.Tensor | None = None      # θ⁻'s outputs on D's states, once known
        self.out_next: torch.Tensor | None = None   # θ⁻'s outputs on D's next states
        self.y: torch.Tensor | None = None

    def signals(self, fresh) -> None:
        a = self.agent
        self.out_next = a.outputs(self.data.next_obs, a.target)
        self.y = a.teaching_signal(self.data, self.out_s, self.out_next) if self.precompute else None

    def step(self, idx: torch.Tensor, active) -> torch.Tensor:
        mb = self.data.index(idx[0])
        y = self.y[idx[0]] if self.precompute else self.agent.teaching_signal(mb)
        return self.agent.descend(mb, y)[None]

    def end_subproblem(self, s: int, stats: dict) -> None:
        self.out_s, extra = self.agent.measured_outputs(self.data.obs)
        self.agent.end_subproblem(self.data, self.out_s, self.out_next, stats, extra)
