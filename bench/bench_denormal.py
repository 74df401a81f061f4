"""What denormal Adam moments cost a fused Adam step, with and without ``flush_denormal``.

The Table-1 (U=80) runs slowed from ≈ 575 to ≈ 780 s per iteration as the Adam moments of dead
units (zero gradient, decaying by β each step) went below 1.2e-38; ``flush_denormal`` (default
true since 0dea62f) sets FTZ/DAZ. Here, side by side in one process, alternating round by round:
a fused Adam step over the Dueling DPN net's parameters (3.3 M) whose gradients are zero (dead
units) with

- moments in the normal range (1e-3 / 1e-6), IEEE arithmetic;
- moments denormal (1e-39 / 1e-39), IEEE arithmetic (``flush_denormal=false``);
- moments denormal, FTZ/DAZ set (``flush_denormal=true``).

With ``--checkpoint`` the moments are a real run's (its ``agent.optim`` state) instead of the
made-up ones, e.g. a Table-1 DDPN checkpoint at iteration 9 written without the flush.

Run: ``python bench/bench_denormal.py [--checkpoint PATH] [--steps 20] [--rounds 2] [--threads 1]``
→ runs/bench/denormal.json
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import common  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads libgomp)
import torch
from common import bench_cfg, describe, start, write

from dpnlab.agents import agent_class
from dpnlab.agents.dqn import make_adam
from dpnlab.seeds.precision import cpu_float_mode

TINY = torch.finfo(torch.float32).tiny


def params_and_moments(checkpoint: str | None) -> tuple[list[torch.nn.Parameter], list[dict] | None]:
    if checkpoint:
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)["agent"]["optim"]["state"]
        moments = [state[k] for k in sorted(state, key=int)]
        return [torch.nn.Parameter(torch.zeros_like(m["exp_avg"])) for m in moments], moments
    cfg = bench_cfg("ddpn")
    agent = agent_class(cfg.algo.family)(cfg, (84, 84, 1), 25, torch.device("cpu"), cfg.total_steps)
    return [torch.nn.Parameter(p.detach().clone()) for p in agent.net.parameters()], None


def adam_ms(params, moments, kind: str, steps: int) -> tuple[float, float]:
    """ms per step, and the share of denormal moment values at the start."""
    cpu_float_mode(False)   # the moments are set and counted in IEEE arithmetic (DAZ would read them as 0)
    for p in params:
        p.grad = torch.zeros_like(p)
    opt = make_adam(params, 1e-4, torch.device("cpu"))
    opt.step()   # creates the state
    for k, p in enumerate(params):
        s = opt.state[p]
        if moments is not None and kind != "normal":
            s["exp_avg"].copy_(moments[k]["exp_avg"])
            s["exp_avg_sq"].copy_(moments[k]["exp_avg_sq"])
        else:
            s["exp_avg"].fill_(1e-3 if kind == "normal" else 1e-39)
            s["exp_avg_sq"].fill_(1e-6 if kind == "normal" else 1e-39)
    moments_now = [t for p in params for t in (opt.state[p]["exp_avg"], opt.state[p]["exp_avg_sq"])]
    share = sum(int(((t.abs() < TINY) & (t != 0)).sum()) for t in moments_now) / sum(t.numel() for t in moments_now)
    cpu_float_mode(kind == "denormal, flushed")
    t0 = time.perf_counter()
    for _ in range(steps):
        opt.step()
    ms = 1000 * (time.perf_counter() - t0) / steps
    cpu_float_mode(False)
    return ms, share


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="tiny setting: checks the script works")
    args = ap.parse_args()
    if args.quick:
        args.steps, args.rounds = 2, 1
    machine = start(args.threads)
    print(describe(machine), flush=True)
    params, moments = params_and_moments(args.checkpoint)
    kinds = ["normal", "denormal, IEEE", "denormal, flushed"]
    rows: list[dict[str, Any]] = []
    for r in range(args.rounds):
        for kind in (kinds if r % 2 == 0 else kinds[::-1]):
            ms, share = adam_ms(params, moments, kind, args.steps)
            rows.append({"round": r, "moments": kind, "ms_per_step": ms, "denormal_share": share})
            print(f"{kind:18s} {ms:8.2f} ms per Adam step (denormal share of the moments {share:.2f})", flush=True)
    mean = {k: sum(x["ms_per_step"] for x in rows if x["moments"] == k) / args.rounds for k in kinds}
    ratios = {"denormal_IEEE_over_flushed": mean["denormal, IEEE"] / mean["denormal, flushed"],
              "denormal_IEEE_over_normal": mean["denormal, IEEE"] / mean["normal"]}
    print(f"denormal moments: IEEE {ratios['denormal_IEEE_over_flushed']:.1f}x the flushed step, "
          f"{ratios['denormal_IEEE_over_normal']:.1f}x the normal one", flush=True)
    write("denormal", {"machine": machine, "args": vars(args), "params": sum(p.numel() for p in params),
                       "rows": rows, "mean_ms": mean, "ratios": ratios})


if __name__ == "__main__":
    main()
