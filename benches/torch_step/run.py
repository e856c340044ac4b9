#!/usr/bin/env python3
"""Interleaved candle-vs-PyTorch training-step benchmark (A B A B ..., medians).

Each round runs the candle example (`step_bench`, both optimizers) and then the PyTorch script as
separate processes with the same thread count, alternating, so that load from other processes on
the machine hits both sides alike. Reports per-side medians over rounds and the ratio
candle / torch of the full step time (forward + backward + AdamW).

    cargo build --release -p pearl-train --example step_bench
    .venv-bench/bin/python benches/torch_step/run.py --threads 1 --rounds 5 --iters 8

Run from the repository root. Needs torch in the Python running this script (see
docs/training.md for `.venv-bench`).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from collections import defaultdict

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", ".."))


def run_json(cmd, env):
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--iters", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--shape", default="all")
    ap.add_argument("--torch-flags", default="", help="extra flags for torch_step.py, e.g. '--fused'")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "examples", "step_bench"))
    args = ap.parse_args()
    if not os.path.exists(args.bin):
        sys.exit(f"{args.bin} not found: cargo build --release -p pearl-train --example step_bench")

    env = dict(os.environ)
    env["RAYON_NUM_THREADS"] = str(args.threads)
    env["OMP_NUM_THREADS"] = str(args.threads)
    common = ["--shape", args.shape, "--iters", str(args.iters), "--warmup", str(args.warmup), "--json"]
    a_cmd = [args.bin, *common, "--opt", "both"]
    b_cmd = [sys.executable, os.path.join(HERE, "torch_step.py"), "--threads", str(args.threads), *common]
    b_cmd += args.torch_flags.split()

    runs = defaultdict(list)  # (impl, shape) -> list of per-round records
    for r in range(args.rounds):
        for side, cmd in (("A", a_cmd), ("B", b_cmd)):
            for rec in run_json(cmd, env):
                runs[(rec["impl"], rec["shape"])].append(rec)
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)

    med = {}
    print(f"threads={args.threads} rounds={args.rounds} iters/round={args.iters} (medians over rounds "
          f"of per-round medians, ms)")
    print(f"{'impl':14} {'shape':7} {'fwd':>8} {'bwd':>8} {'opt':>8} {'step':>8}")
    for (impl, shape), recs in sorted(runs.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        m = {k: statistics.median(x[k] for x in recs) for k in ("fwd_ms", "bwd_ms", "opt_ms", "step_ms")}
        med[(impl, shape)] = m
        print(f"{impl:14} {shape:7} {m['fwd_ms']:8.2f} {m['bwd_ms']:8.2f} {m['opt_ms']:8.2f} {m['step_ms']:8.2f}")
    print()
    torch_impls = sorted({i for (i, _) in med if i.startswith("torch")})
    for shape in sorted({s for (_, s) in med}):
        for t in torch_impls:
            if (t, shape) not in med:
                continue
            tm = med[(t, shape)]
            for c in ("candle-fused", "candle-candle"):
                if (c, shape) in med:
                    cm = med[(c, shape)]
                    print(f"{shape:7} {c:14} / {t:12}: step {cm['step_ms'] / tm['step_ms']:5.2f}x  "
                          f"fwd {cm['fwd_ms'] / tm['fwd_ms']:5.2f}x  bwd {cm['bwd_ms'] / tm['bwd_ms']:5.2f}x  "
                          f"opt {cm['opt_ms'] / tm['opt_ms']:5.2f}x")


if __name__ == "__main__":
    main()
