"""Seeds trained together: samples/s of gradient work, stacked vs S sequential single-seed updates.

The claim tested is that at batch 32 the Nature CNN is overhead-bound on a CPU, so putting S
seeds' minibatches through one pass (dpnlab/seeds/stacked.py) gives more samples per second than S
single-seed updates, and bf16 gains more at the larger effective batch. This measures it in
one process, alternating the variants round by round (so a busy neighbour or a frequency
change hits all of them alike), on Table 1's shape: 84×84×1 obs, 25 actions (reacher 5-DOF),
batch 32, DDPN by default.

For each precision (fp32, bf16) and S (1, 2, 5), one UpdatePNetwork (N=1, U=--epochs over a
D of --memory transitions per seed) is timed for:

* ``sequential`` — S single-seed updates one after another: ``Agent.update`` (today's path)
  for fp32; for bf16 (which ``Agent`` lacks) S stacked groups of one seed each;
* ``vmap`` — the S seeds stacked, ``torch.func.functional_call`` under ``torch.vmap``;
* ``grouped`` — the S seeds stacked, grouped convolutions + ``baddbmm``;
* ``grouped_cl`` — ``grouped`` with activations and conv weights in ``channels_last`` memory;
* ``grouped_compile`` — ``grouped``'s forward through ``torch.compile`` (inductor, static shapes;
  its compile time is the warm-up's, reported apart). These two only for S in ``--extra-seeds``
  (default 5: the case that matters, and compiling every S would not fit the 10 minutes).

"Samples of gradient work" = S·U·|D| minibatch samples per call; the time is the whole
call, so it includes the teaching-signal passes over D (once per sub-problem) and the Bellman
error, as a real update does. GFLOP/s counts the training passes only (≈ 3× the forward's
FLOPs per sample), so it slightly understates the work done; it is printed beside the CPU's
peak (bench/common.py ``peak_gflops``: threads × nominal GHz × FLOPs/cycle — 64 for AVX-512
FMA fp32, 2048 for AMX-BF16). Default |D| = 256 (8 whole minibatches, so a compiled forward
sees one training shape) and U = 1, to fit ``make bench``'s 10 minutes on 2 busy cores.

Run: ``python bench/bench_stacked.py [--threads 2] [--rounds 3]``; ``--quick`` is a tiny
setting that checks the script works (written to runs/bench/stacked_quick.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path
from typing import Any

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
import torch
from common import N_ACTIONS, OBS, bench_cfg, describe, filled_memory, peak_gflops, start, write
from torch import nn

from dpnlab.agents import agent_class, dqn
from dpnlab.memory import Memory
from dpnlab.seeds.stacked import StackedAgents
from dpnlab.seeds.stacked_forward import StackedForward

VARIANTS = ("sequential", "vmap", "grouped", "grouped_cl", "grouped_compile")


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


class ChannelsLastForward(StackedForward):
    """``forward="grouped"`` with activations and conv weights in channels_last (NHWC) memory."""

    memory_format = torch.channels_last


def compiled_forward(fwd: StackedForward):
    """``torch.compile`` (inductor, static shapes) of the grouped forward; a plain callable."""
    fn = torch.compile(fwd._grouped, dynamic=False)
    return lambda params, obs: fn(params, obs)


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
            mode = "vmap" if name == "vmap" else "grouped"
            group = StackedAgents(made, precision=precision, forward=mode)
            if name == "grouped_cl":
                group.fwd = ChannelsLastForward(made[0].net, "grouped")
            elif name == "grouped_compile":
                group.fwd = compiled_forward(group.fwd)
            self.groups = [group]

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
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"any of {', '.join(VARIANTS)}")
    ap.add_argument("--extra-seeds", default="5", help="S values that also get grouped_cl/grouped_compile")
    ap.add_argument("--algo", default="ddpn")
    ap.add_argument("--memory", type=int, default=256, help="|D| per seed (Table 1: E=450; 256: 8 whole batches)")
    ap.add_argument("--epochs", type=int, default=1, help="U per timed update (Table 1: 80)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median is reported")
    ap.add_argument("--quick", action="store_true", help="tiny setting: checks the script works")
    ap.add_argument("--out", default=None, help="JSON path (default runs/bench/stacked[_quick].json)")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.extra_seeds, args.memory, args.epochs, args.rounds = "1,2", "2", 64, 1, 1
    seeds = [int(s) for s in args.seeds.split(",")]
    extra_seeds = {int(s) for s in args.extra_seeds.split(",")}
    precisions, variants = args.precisions.split(","), args.variants.split(",")
    machine = start(args.threads)

    cfg = bench_cfg(args.algo, "device=cpu", f"threads={args.threads}", batch_size=32, epochs=args.epochs,
                    memory=max(args.memory, 32), loss_threshold=0)
    memories = [filled_memory(args.memory, 100 + s) for s in range(max(seeds))]
    flops = forward_flops(agent_class(cfg.algo.family)(cfg, OBS, N_ACTIONS, torch.device("cpu"), 1).net)
    peak = peak_gflops(machine, cores=min(args.threads, machine["cores"] or args.threads))
    print(f"{describe(machine)}; {args.algo}, batch 32, |D|={args.memory}, U={args.epochs}, "
          f"forward {flops / 1e6:.1f} MFLOP/sample; peak ≈ {peak['fp32_gflops']:.0f} GFLOP/s fp32, "
          f"{peak['bf16_gflops']:.0f} bf16 ({peak['cores']} cores × {peak['ghz']:.2f} GHz)", flush=True)

    def wanted(v: str, s: int) -> bool:
        return v in ("sequential", "vmap", "grouped") or s in extra_seeds

    built = {(p, s, v): Variant(v, cfg, s, p, memories) for p in precisions for s in seeds for v in variants
             if wanted(v, s)}
    warmup_s: dict[tuple[str, int, str], float] = {}
    for key, variant in built.items():   # warm-up: vmap tracing, allocator, oneDNN primitives, compilation
        warmup_s[key] = variant()
    print("warm-up done: " + ", ".join(f"{k[2]}/{k[0]}/S={k[1]} {t:.0f}s" for k, t in warmup_s.items()
                                       if "compile" in k[2]), flush=True)
    times: dict[tuple[str, int, str], list[float]] = {k: [] for k in built}
    for r in range(args.rounds):
        order = list(built.items())
        for key, variant in (order if r % 2 == 0 else order[::-1]):   # alternate the order too
            times[key].append(variant())
        print(f"round {r + 1}/{args.rounds} done ({common.load()['uptime']})", flush=True)

    results = []
    for (p, s, v), ts in times.items():
        samples = s * args.epochs * args.memory
        sps = samples / statistics.median(ts)
        gflops = sps * 3 * flops / 1e9
        peak_p = peak["fp32_gflops"] if p == "fp32" else peak["bf16_gflops"]
        results.append({"precision": p, "seeds": s, "variant": v, "samples_per_call": samples, "times_s": ts,
                        "warmup_s": warmup_s[(p, s, v)], "samples_per_s": sps, "train_gflop_per_s": gflops,
                        "fraction_of_peak": gflops / peak_p if peak_p else None,
                        "fraction_of_fp32_peak": gflops / peak["fp32_gflops"] if peak["fp32_gflops"] else None})
    by = {(r["precision"], r["seeds"], r["variant"]): r for r in results}
    print(f"\n{'prec':5} {'S':>2} {'variant':16} {'samples/s':>10} {'x seq':>6} {'GFLOP/s':>8} {'% peak':>7}")
    for p in precisions:
        for s in seeds:
            for v in variants:
                r = by.get((p, s, v))
                if r is None:
                    continue
                seq = by.get((p, s, "sequential"))
                rel = f"{r['samples_per_s'] / seq['samples_per_s']:5.2f}x" if seq else "     -"
                print(f"{p:5} {s:2d} {v:16} {r['samples_per_s']:10.0f} {rel} {r['train_gflop_per_s']:8.1f} "
                      f"{100 * (r['fraction_of_peak'] or 0):6.1f}%")
    ratios = {}
    if "fp32" in precisions and "bf16" in precisions:
        for s in seeds:
            best = {p: max((by[(p, s, v)] for v in variants if (p, s, v) in by), key=lambda r: r["samples_per_s"])
                    for p in ("fp32", "bf16")}
            ratios[s] = {"best_fp32": best["fp32"]["variant"], "best_bf16": best["bf16"]["variant"],
                         "bf16_over_fp32": best["bf16"]["samples_per_s"] / best["fp32"]["samples_per_s"]}
            print(f"S={s}: best bf16 ({best['bf16']['variant']}) / best fp32 ({best['fp32']['variant']}) = "
                  f"{ratios[s]['bf16_over_fp32']:.2f}x")
    if 1 in seeds and 5 in seeds:
        for p in precisions:
            one, five = (max(r["samples_per_s"] for k, r in by.items() if k[0] == p and k[1] == s) for s in (1, 5))
            ratios[f"{p}_S5_over_S1"] = five / one
            print(f"{p}: best S=5 / best S=1 samples/s = {five / one:.2f}x")
    settings = {"algo": args.algo, "obs": list(OBS), "n_actions": N_ACTIONS, "batch_size": 32,
                "memory": args.memory, "epochs": args.epochs, "target_updates": 1, "rounds": args.rounds,
                "quick": args.quick, "forward_mflop_per_sample": flops / 1e6, "peak": peak,
                "note": "time = whole UpdatePNetwork call (signal passes + Bellman error included); "
                        "samples = S*U*|D|; GFLOP/s = training passes only (3x forward); median of rounds; "
                        "variants alternate within each round, the order reversed every other round"}
    write("stacked_quick" if args.quick else "stacked",
          {"machine": machine, "settings": settings, "results": results, "ratios": ratios},
          Path(args.out) if args.out else None)


if __name__ == "__main__":
    main()
