"""Seeds trained together: samples/s of gradient work, stacked vs S sequential single-seed updates.

Issue 8's claim is that at batch 32 the Nature CNN is overhead-bound on a CPU, so putting S
seeds' minibatches through one pass (dpnlab/stacked.py) gives more samples per second than S
single-seed updates, and bf16 gains more at the larger effective batch. This measures it in
one process, alternating the variants round by round (so a busy neighbour or a frequency
change hits all of them alike), on Table 1's shape: 84×84×1 obs, 25 actions (reacher 5-DOF),
batch 32, DDPN by default.

For each precision (fp32, bf16) and S (1, 2, 5), one UpdatePNetwork (N=1, U=--epochs over a
D of --memory transitions per seed) is timed for:

* ``sequential`` — S single-seed updates one after another: ``Agent.update`` (today's path)
  for fp32; for bf16 (which ``Agent`` lacks) S stacked groups of one seed each;
* ``vmap`` — the S seeds stacked, ``torch.func.functional_call`` under ``torch.vmap``;
* ``grouped`` — the S seeds stacked, grouped convolutions + ``baddbmm``.

"Samples of gradient work" = S·U·|D| minibatch samples per call; the time is the whole
call, so it includes the teaching-signal passes over D (once per sub-problem) and the Bellman
error, as a real update does. GFLOP/s counts the training passes only (≈ 3× the forward's
FLOPs per sample), so it slightly understates the work done.

Run: ``python bench/bench_stacked.py [--threads 2] [--rounds 3]``; ``--quick`` is a tiny
setting that checks the script works (written to runs/bench/stacked_quick.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dpnlab.agents import agent_class, dqn
from dpnlab.config import compose
from dpnlab.memory import Memory
from dpnlab.stacked import StackedAgents

OBS = (84, 84, 1)
N_ACTIONS = 25   # reacher, 5 DOF


def cpu_info() -> dict[str, Any]:
    """Model name and the flags that decide bf16 speed (AMX, AVX-512 BF16) from /proc/cpuinfo."""
    model, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    wanted = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    return {"cpu": model or platform.processor() or "unknown", "flags": [f for f in wanted if f in flags],
            "cores": os.cpu_count()}


def forward_flops(net: nn.Module) -> int:
    """FLOPs (2·MACs) of one sample's forward pass through the convolutions and fc layers."""
    total = 0

    def hook(module: nn.Module, _inp: Any, out: torch.Tensor) -> None:
        nonlocal total
        if isinstance(module, nn.Conv2d):
            k = module.in_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
            total += 2 * k * out[0].numel()
        elif isinstance(module, nn.Linear):
            total += 2 * module.in_features * module.out_features

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, nn.Conv2d | nn.Linear)]
    with torch.no_grad():
        net(torch.zeros(1, *OBS, dtype=torch.uint8))
    for h in handles:
        h.remove()
    return total


def filled_memory(n: int, seed: int) -> Memory:
    rng = np.random.default_rng(seed)
    m = Memory(n, OBS)
    for _ in range(n):
        m.add(rng.integers(0, 256, OBS, dtype=np.uint8), int(rng.integers(N_ACTIONS)), float(rng.normal()),
              rng.integers(0, 256, OBS, dtype=np.uint8), False)
    return m


class Variant:
    """One way of running S seeds' UpdatePNetwork, built once and timed repeatedly."""

    def __init__(self, name: str, cfg: Any, seeds: int, precision: str, memories: list[Memory]):
        self.name, self.memories = name, memories[:seeds]
        cls = agent_class(cfg.algo.family)
        made: list[dqn.Agent] = [cls(dataclasses.replace(cfg, seed=s), OBS, N_ACTIONS, torch.device("cpu"),
                                     cfg.total_steps) for s in range(seeds)]
        self.agents = made
        self.groups: list[StackedAgents] = []
        if name == "sequential" and precision != "fp32":
            self.groups = [StackedAgents([a], precision=precision) for a in made]
        elif name != "sequential":
            self.groups = [StackedAgents(made, precision=precision, forward=name)]

    def __call__(self) -> float:
        t0 = time.perf_counter()
        if self.name == "sequential" and not self.groups:
            for a, m in zip(self.agents, self.memories):
                a.update(m, 1)
        elif self.name == "sequential":
            for g, m in zip(self.groups, self.memories):
                g.update([m], 1)
        else:
            self.groups[0].update(self.memories, 1)
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seeds", default="1,2,5", help="S values, comma-separated")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--variants", default="sequential,vmap,grouped")
    ap.add_argument("--algo", default="ddpn")
    ap.add_argument("--memory", type=int, default=450, help="|D| per seed (Table 1: E=450)")
    ap.add_argument("--epochs", type=int, default=2, help="U per timed update (Table 1: 80)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median is reported")
    ap.add_argument("--quick", action="store_true", help="tiny setting: checks the script works")
    ap.add_argument("--out", default=None, help="JSON path (default runs/bench/stacked[_quick].json)")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.memory, args.epochs, args.rounds = "1,2", 64, 1, 1
    out = Path(args.out or f"runs/bench/stacked{'_quick' if args.quick else ''}.json")
    seeds = [int(s) for s in args.seeds.split(",")]
    precisions, variants = args.precisions.split(","), args.variants.split(",")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cfg = compose([f"algo={args.algo}", "task=reacher", "task.experiment=bench", "device=cpu",
                   f"threads={args.threads}", "learn.batch_size=32", f"learn.epochs={args.epochs}",
                   f"learn.memory={max(args.memory, 32)}", "learn.loss_threshold=0"])
    memories = [filled_memory(args.memory, 100 + s) for s in range(max(seeds))]
    flops = forward_flops(agent_class(cfg.algo.family)(cfg, OBS, N_ACTIONS, torch.device("cpu"), 1).net)
    machine = {**cpu_info(), "torch": torch.__version__, "threads": args.threads,
               "python": platform.python_version(), "loadavg_start": os.getloadavg()}
    print(f"{machine['cpu']} ({', '.join(machine['flags'])}), torch {torch.__version__}, {args.threads} threads, "
          f"load {machine['loadavg_start'][0]:.1f}; {args.algo}, batch 32, |D|={args.memory}, U={args.epochs}, "
          f"forward {flops / 1e6:.1f} MFLOP/sample", flush=True)

    built = {(p, s, v): Variant(v, cfg, s, p, memories) for p in precisions for s in seeds for v in variants}
    for variant in built.values():   # warm-up: first calls pay for vmap tracing, allocator, oneDNN primitives
        variant()
    times: dict[tuple[str, int, str], list[float]] = {k: [] for k in built}
    for r in range(args.rounds):
        for key, variant in built.items():
            times[key].append(variant())
        print(f"round {r + 1}/{args.rounds} done", flush=True)

    results = []
    for (p, s, v), ts in times.items():
        samples = s * args.epochs * args.memory
        sps = samples / statistics.median(ts)
        results.append({"precision": p, "seeds": s, "variant": v, "samples_per_call": samples, "times_s": ts,
                        "samples_per_s": sps, "train_gflop_per_s": sps * 3 * flops / 1e9})
    by = {(r["precision"], r["seeds"], r["variant"]): r["samples_per_s"] for r in results}
    print(f"\n{'prec':5} {'S':>2} " + " ".join(f"{v + ' smp/s':>17}" for v in variants)
          + "".join(f" {v + '/seq':>12}" for v in variants if v != "sequential"))
    for p in precisions:
        for s in seeds:
            row = f"{p:5} {s:2d} " + " ".join(f"{by[(p, s, v)]:17.0f}" for v in variants)
            if "sequential" in variants:
                row += "".join(f" {by[(p, s, v)] / by[(p, s, 'sequential')]:11.2f}x"
                               for v in variants if v != "sequential")
            print(row)
    if "fp32" in precisions and "bf16" in precisions:
        for s in seeds:
            best = {p: max(by[(p, s, v)] for v in variants) for p in ("fp32", "bf16")}
            print(f"S={s}: best bf16 / best fp32 = {best['bf16'] / best['fp32']:.2f}x")
    machine["loadavg_end"] = os.getloadavg()
    out.parent.mkdir(parents=True, exist_ok=True)
    settings = {"algo": args.algo, "obs": list(OBS), "n_actions": N_ACTIONS, "batch_size": 32,
                "memory": args.memory, "epochs": args.epochs, "target_updates": 1, "rounds": args.rounds,
                "quick": args.quick, "forward_mflop_per_sample": flops / 1e6,
                "note": "time = whole UpdatePNetwork call (signal passes + Bellman error included); "
                        "samples = S*U*|D|; GFLOP/s = training passes only (3x forward)"}
    out.write_text(json.dumps({"machine": machine, "settings": settings, "results": results}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
