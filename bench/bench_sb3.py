"""Beside Stable-Baselines3: DQN gradient-step throughput, and sample efficiency at 2400 samples.

(a) ``step``: our DQN update against SB3 DQN's ``train()`` on the same net and inputs, in one
process, alternating round by round. Ours is what ``dpnlab.agents.dqn.Agent.learn_step`` does
per env step: draw a minibatch of 32 from D, the teaching signal from θ⁻ (Eq. 4), one Adam
step on the Huber loss, one host read of the loss (without the target copy every 150 env
steps, which SB3's ``train`` leaves out too). SB3's is ``model.train(gradient_steps=K,
batch_size=32)``: its ReplayBuffer sample, target pass, Huber loss, ``loss.item()``, gradient
clipping (max_grad_norm 10), Adam. The nets are the same: the Nature CNN (SB3's ``NatureCNN``
features → 512 → 25, ``CnnPolicy`` with ``net_arch=[]``) on 84×84×1 uint8 images scaled to
[0, 1], 25 actions; same lr (1e-4), γ (0.99), torch threads, and the same 2400 transitions in
both replays (SB3's channel-first copy). Steps/s per round, the median, and the ratio.
→ runs/bench/sb3_step.json

(b) ``efficiency``: SB3 DQN on ``dpnlab/Reacher-v0`` (n_dof=5, zero_pose="+y", TimeLimit T=30)
for 3 seeds at the paper's budget, 2400 samples = 80 episodes, with the schedule of our DQN
(``conf/algo/dqn.yaml``) written in SB3's terms: ``learning_starts=32`` (ours starts when D
holds one minibatch), ``train_freq=1, gradient_steps=1`` (one step per env step),
``exploration_fraction=0.5`` from ε=1 to 0.05 (ours: linear over half the budget),
``target_update_interval=150`` (one iteration of samples), ``buffer_size=2400`` (ours: the
whole budget), batch 32, lr 1e-4, γ=0.99, Huber. Greedy evaluation as ours logs
``eval/avg_reward``: the mean step reward of one greedy episode, after every 150 samples; the
final value per seed, then mean ± std over seeds; wall time per seed (learn + evals).
``--ours`` also runs ``dpnlab train seeds=[0,1,2]`` for ddpn and dqn (``--ours-preset``,
default fig5_cpu) in a subprocess with a temporary MLflow store and reads each seed's last
``eval/avg_reward`` and wall time from it. → runs/bench/sb3_efficiency.json

Run: ``python bench/bench_sb3.py [--part step|efficiency|both] [--threads 2] [--ours]``
(default both parts, ours not run: a few minutes on 2 cores; ``--quick`` checks it works).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import time
from typing import Any

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
import numpy as np
import torch
from common import N_ACTIONS, OBS, OUT_DIR, ROOT, describe, dpnlab_train, filled_memory, machine_info, setup, write

BATCH = 32


# ----------------------------------------------------------------------------- (a) step throughput
def sb3_model(memory, threads: int, seed: int = 0):
    """SB3 DQN (CnnPolicy) on a channel-first 84×84×1 space whose replay holds ``memory``'s transitions."""
    import gymnasium as gym
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import configure

    class Spaces(gym.Env):   # the spaces only: train() never touches the env
        observation_space = gym.spaces.Box(0, 255, (OBS[2], OBS[0], OBS[1]), np.uint8)
        action_space = gym.spaces.Discrete(N_ACTIONS)

        def reset(self, *, seed=None, options=None):
            return np.zeros(self.observation_space.shape, np.uint8), {}

        def step(self, action):
            return np.zeros(self.observation_space.shape, np.uint8), 0.0, False, False, {}

    n = len(memory)
    model = DQN("CnnPolicy", Spaces(), buffer_size=n, learning_starts=0, batch_size=BATCH, learning_rate=1e-4,
                gamma=0.99, device="cpu", seed=seed, verbose=0)
    model.set_logger(configure(None, []))
    torch.set_num_threads(threads)
    data = memory.all()
    chw = (0, 3, 1, 2)
    obs, nxt = data.obs.permute(*chw).numpy(), data.next_obs.permute(*chw).numpy()
    for i in range(n):
        model.replay_buffer.add(obs[i:i + 1], nxt[i:i + 1], np.array([int(data.actions[i])]),
                                np.array([float(data.rewards[i])], np.float32),
                                np.array([bool(data.terminated[i])]), [{}])
    return model


def our_agent(threads: int, seed: int = 0):
    from dpnlab.agents import agent_class
    from dpnlab.config import compose
    cfg = compose(["algo=dqn", "task=reacher", "task.experiment=bench", "device=cpu", f"threads={threads}",
                   f"learn.batch_size={BATCH}", f"seed={seed}"])
    return agent_class(cfg.algo.family)(cfg, OBS, N_ACTIONS, torch.device("cpu"), cfg.total_steps), cfg


def ours_steps(agent, memory, k: int) -> float:
    """k of learn_step's gradient steps (sample, signal, descend, one loss read each); seconds."""
    t0 = time.perf_counter()
    for _ in range(k):
        batch = memory.sample(BATCH, agent.gen)
        loss = float(agent.descend(batch, agent.teaching_signal(batch)))
        assert loss == loss, "non-finite loss"
    return time.perf_counter() - t0


def sb3_steps(model, k: int) -> float:
    t0 = time.perf_counter()
    model.train(gradient_steps=k, batch_size=BATCH)
    return time.perf_counter() - t0


def same_net(agent, model) -> dict[str, Any]:
    ours = sum(p.numel() for p in agent.net.parameters())
    theirs = sum(p.numel() for p in model.q_net.parameters())
    return {"ours_params": ours, "sb3_params": theirs, "equal": ours == theirs,
            "sb3_q_net": str(model.q_net).replace("\n", " ")}


def bench_step(args) -> dict[str, Any]:
    results = []
    memory = filled_memory(args.replay, seed=123)
    for threads in args.threads:
        setup(threads)
        agent, cfg = our_agent(threads)
        model = sb3_model(memory, threads)
        net = same_net(agent, model)
        print(f"threads={threads}: ours {cfg.algo.name} ({cfg.algo.loss}, {cfg.learn.optimizer} lr {cfg.learn.lr}) "
              f"{net['ours_params']} params, SB3 {net['sb3_params']} params", flush=True)
        ours_steps(agent, memory, args.warmup)
        sb3_steps(model, args.warmup)
        t_ours, t_sb3 = [], []
        for r in range(args.rounds):
            torch.set_num_threads(threads)      # SB3 must not have changed it; assert below
            for name in (("ours", "sb3") if r % 2 == 0 else ("sb3", "ours")):     # alternate which goes first
                if name == "ours":
                    t_ours.append(ours_steps(agent, memory, args.steps))
                else:
                    t_sb3.append(sb3_steps(model, args.steps))
            assert torch.get_num_threads() == threads
            print(f"  round {r + 1}/{args.rounds}: ours {args.steps / t_ours[-1]:.1f} steps/s, "
                  f"SB3 {args.steps / t_sb3[-1]:.1f} steps/s", flush=True)
        ratios = [b / a for a, b in zip(t_ours, t_sb3)]          # (ours steps/s) / (SB3 steps/s) per round
        row = {"threads": threads, "steps_per_round": args.steps, "rounds": args.rounds,
               "ours_times_s": t_ours, "sb3_times_s": t_sb3,
               "ours_steps_per_s": args.steps / statistics.median(t_ours),
               "sb3_steps_per_s": args.steps / statistics.median(t_sb3),
               "ratio_per_round": ratios, "ratio_median": statistics.median(ratios),
               "ours_ms_per_step": 1000 * statistics.median(t_ours) / args.steps,
               "sb3_ms_per_step": 1000 * statistics.median(t_sb3) / args.steps, "net": net}
        results.append(row)
        print(f"threads={threads}: ours {row['ours_steps_per_s']:.1f} steps/s ({row['ours_ms_per_step']:.1f} ms), "
              f"SB3 {row['sb3_steps_per_s']:.1f} steps/s ({row['sb3_ms_per_step']:.1f} ms); "
              f"ours/SB3 = {row['ratio_median']:.2f}x (median of per-round ratios)", flush=True)
    return {"settings": {"batch_size": BATCH, "replay": args.replay, "obs": list(OBS), "n_actions": N_ACTIONS,
                         "warmup_steps": args.warmup,
                         "ours": "dqn.Agent: memory.sample(32) + teaching_signal + descend + float(loss)",
                         "sb3": "DQN.train(gradient_steps=K, batch_size=32), CnnPolicy (NatureCNN, net_arch=[])"},
            "results": results}


# ----------------------------------------------------------------------------- (b) sample efficiency
def reacher_env():
    import dpnlab_tasks  # noqa: F401  (registers the ids)
    import gymnasium as gym
    return gym.make("dpnlab/Reacher-v0", n_dof=5, zero_pose="+y", max_episode_steps=30)


def greedy_episode(model, env, seed: int) -> float:
    """Mean step reward of one greedy episode (what ours logs as eval/avg_reward)."""
    obs, _ = env.reset(seed=seed)
    total, n, done = 0.0, 0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, r, term, trunc, _ = env.step(int(action))
        total, n, done = total + float(r), n + 1, term or trunc
    return total / max(n, 1)


def sb3_efficiency_seed(seed: int, samples: int, every: int) -> dict[str, Any]:
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    from dpnlab.envs import episode_seed
    env, eval_env = reacher_env(), reacher_env()
    curve: list[tuple[int, float]] = []

    class Evaluate(BaseCallback):     # after every `every` samples: one greedy episode, as ours per iteration
        def _on_step(self) -> bool:
            if self.num_timesteps % every == 0:
                k = self.num_timesteps // every - 1
                curve.append((self.num_timesteps, greedy_episode(self.model, eval_env, episode_seed(seed, 1, k))))
            return True

    t0 = time.perf_counter()
    model = DQN("CnnPolicy", env, buffer_size=samples, learning_starts=BATCH, batch_size=BATCH, train_freq=1,
                gradient_steps=1, target_update_interval=150, exploration_fraction=0.5, exploration_initial_eps=1.0,
                exploration_final_eps=0.05, learning_rate=1e-4, gamma=0.99, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=samples, callback=Evaluate())
    wall = time.perf_counter() - t0
    final = [greedy_episode(model, eval_env, episode_seed(seed, 1, 1000 + k)) for k in range(5)]
    env.close(), eval_env.close()
    return {"seed": seed, "wall_s": wall, "final_eval": curve[-1][1] if curve else float("nan"),
            "final_eval_5_episodes": final, "curve": curve, "updates": int(model._n_updates)}


def summary(values: list[float]) -> dict[str, float]:
    return {"mean": float(np.mean(values)), "std": float(np.std(values, ddof=1)) if len(values) > 1 else 0.0,
            "n": len(values)}


def seeds_committed() -> bool:
    """True once the lead's `seeds:` commit (dpnlab train seeds=[...]) is in the history."""
    log = subprocess.run(["git", "log", "--format=%s"], cwd=ROOT, capture_output=True, text=True).stdout
    return any(line.startswith("seeds:") for line in log.splitlines())


def ours_efficiency(algo: str, seeds: list[int], preset: str, extra: list[str]) -> dict[str, Any]:
    """`dpnlab train experiment=<preset> algo=<algo> seeds=[...]` in a subprocess; read MLflow."""
    # (no hydra/launcher override: `train` runs no launcher, and the presets set joblib's n_jobs)
    res = dpnlab_train([f"experiment={preset}", f"algo={algo}", f"seeds=[{','.join(map(str, seeds))}]", "threads=1",
                        *extra], ("eval/avg_reward",))
    rows = []
    for run in res["runs"]:
        hist = run["metrics"]["eval/avg_reward"]
        if hist:
            rows.append({"seed": run["seed"], "status": run["status"], "final_eval": hist[-1][2],
                         "samples": hist[-1][0], "run_wall_s": ((run["end_ms"] or 0) - run["start_ms"]) / 1000,
                         "curve": [(step, value) for step, _, value in hist]})
    return {"algo": algo, "command": res["command"], "process_wall_s": res["process_wall_s"], "seeds": rows,
            "final_eval": summary([r["final_eval"] for r in rows])}


def bench_efficiency(args) -> dict[str, Any]:
    args.partial = None if args.ours_only else f"sb3_efficiency{'_quick' if args.quick else ''}_partial"
    setup(args.threads[0])
    seeds = list(range(args.seeds))
    out: dict[str, Any] = {"settings": {
        "env": "dpnlab/Reacher-v0 n_dof=5 zero_pose=+y max_episode_steps=30", "samples": args.samples,
        "eval": "mean step reward of one greedy episode, every 150 samples (ours: eval/avg_reward per iteration); "
                "final = the last; also 5 more greedy episodes at the end",
        "sb3": {"policy": "CnnPolicy (NatureCNN)", "buffer_size": args.samples, "learning_starts": BATCH,
                "batch_size": BATCH, "train_freq": 1, "gradient_steps": 1, "target_update_interval": 150,
                "exploration": "linear 1.0 -> 0.05 over exploration_fraction=0.5 of the budget", "lr": 1e-4,
                "gamma": 0.99, "loss": "huber (SB3), max_grad_norm 10",
                "why": "our DQN's schedule (conf/algo/dqn.yaml) in SB3's terms: start at one minibatch, one step per "
                       "env step, target copy per 150 samples, ε over half the budget, replay = the whole budget"},
        "threads": args.threads[0]}}
    sb3 = []
    for s in seeds if not args.ours_only else []:
        row = sb3_efficiency_seed(s, args.samples, 150)
        sb3.append(row)
        print(f"SB3 DQN seed {s}: final greedy eval {row['final_eval']:.3f}, {row['wall_s']:.0f} s", flush=True)
        if args.partial:      # after every seed, so that a run cut short keeps what it measured
            write(args.partial, {**out, "machine": machine_info(1), "sb3_dqn_partial": sb3})
    if sb3:
        out["sb3_dqn"] = {"seeds": sb3, "final_eval": summary([r["final_eval"] for r in sb3]),
                          "wall_s": summary([r["wall_s"] for r in sb3])}
        e = out["sb3_dqn"]["final_eval"]
        print(f"SB3 DQN: final greedy eval {e['mean']:.3f} ± {e['std']:.3f} over {e['n']} seeds", flush=True)
    if args.ours or args.ours_only:
        if not seeds_committed():
            print("--ours: no 'seeds:' commit yet (dpnlab train seeds=[...]); skipped", flush=True)
            out["ours"] = "skipped: no 'seeds:' commit in git log yet"
        else:
            out["ours"] = {algo: ours_efficiency(algo, seeds, args.ours_preset, args.ours_extra)
                           for algo in ("ddpn", "dqn")}
            for algo, res in out["ours"].items():
                e = res["final_eval"]
                print(f"ours {algo}: final greedy eval {e['mean']:.3f} ± {e['std']:.3f}, "
                      f"{res['process_wall_s']:.0f} s for {len(seeds)} seeds together", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=("step", "efficiency", "both"), default="both")
    ap.add_argument("--threads", default="2", help="(a) comma-separated thread counts; (b) uses 1")
    ap.add_argument("--steps", type=int, default=150, help="(a) gradient steps per round")
    ap.add_argument("--rounds", type=int, default=6, help="(a) alternating rounds (the order alternates too)")
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--replay", type=int, default=2400, help="(a) transitions in both replays")
    ap.add_argument("--samples", type=int, default=2400, help="(b) env steps per seed (paper: 80 x 30)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--ours", action="store_true", help="(b) also dpnlab train seeds=[...] for ddpn and dqn")
    ap.add_argument("--ours-only", action="store_true",
                    help="(b) only our runs, merged into an existing sb3_efficiency.json (its SB3 part kept)")
    ap.add_argument("--ours-preset", default="fig5_cpu")
    ap.add_argument("--ours-extra", nargs="*", default=[], help="(b) more overrides for our runs")
    ap.add_argument("--quick", action="store_true", help="tiny setting: checks the script works")
    args = ap.parse_args()
    args.threads = [int(t) for t in args.threads.split(",")]
    suffix = ""
    if args.quick:
        args.steps, args.rounds, args.warmup, args.replay, args.samples, args.seeds = 10, 2, 2, 64, 300, 1
        suffix = "_quick"
    if args.ours_only:
        args.part = "efficiency"
    if args.part in ("step", "both"):
        machine = machine_info(args.threads)
        print(describe(machine), flush=True)
        write(f"sb3_step{suffix}", {"machine": machine, **bench_step(args)})
    if args.part in ("efficiency", "both"):
        args.threads = [1]
        machine = machine_info(1)
        print(describe(machine), flush=True)
        payload = {"machine": machine, **bench_efficiency(args)}
        path = OUT_DIR / f"sb3_efficiency{suffix}.json"
        if args.ours_only and path.exists():
            old = json.loads(path.read_text())
            payload = {**old, "ours": payload.get("ours"), "machine_ours": machine}
        write(f"sb3_efficiency{suffix}", payload)


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
