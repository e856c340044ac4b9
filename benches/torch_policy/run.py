"""Interleaved A B A B: `pearl bench` (candle) vs the PyTorch eager stand-in with the same shapes.

Usage: .venv-bench/bin/python benches/torch_policy/run.py [--rounds 3] [--iters 10] [--train] [--composite]
       [--baseline OPS]
Prints a Markdown table of median latencies (median over rounds) and the candle/PyTorch ratio.
`--train` compares supervised training steps (K = 4, batch 8 and 32; see torch_policy.py).
`--composite` adds Pearl with its fused CPU kernels off (`PEARL_FUSED=0`, the composite candle
expressions) as a third command in the same interleaving: the before / after of the fusion.
`--baseline OPS` adds Pearl with `PEARL_FUSED=OPS` (a list of fused ops, e.g. every op but the
one a change adds) in the same interleaving.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PEARL = os.environ.get("PEARL", str(ROOT / "target/release/pearl"))
SETTINGS = [(0, 1), (4, 1), (0, 8), (4, 8)]


def pearl_median(k, b, iters, train=False, fused="1"):
    cmd = [PEARL, "bench", "--k", str(k), "--horizon", "8", "--batch", str(b), "--iters", str(iters)] + (["--train"] if train else [])
    env = {**os.environ, "RAYON_NUM_THREADS": "1", "PEARL_FUSED": fused}
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    row = [l for l in out.splitlines() if l.startswith(f"| {k} | 8 | {b} |")][0]
    return float(row.split("|")[4])


def torch_median(k, b, iters, train=False):
    out = subprocess.run([sys.executable, str(Path(__file__).parent / "torch_policy.py"), "--k", str(k), "--batch", str(b),
                          "--iters", str(iters), "--threads", "1"] + (["--train"] if train else []),
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["median_ms"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--composite", action="store_true", help="also time PEARL_FUSED=0")
    ap.add_argument("--baseline", metavar="OPS", help="also time PEARL_FUSED=OPS")
    a = ap.parse_args()
    settings = [(4, 8), (4, 32)] if a.train else SETTINGS
    # Pearl's variants by PEARL_FUSED value: every fused op, then the optional baselines.
    variants = ["1"] + (["0"] if a.composite else []) + ([a.baseline] if a.baseline else [])
    res = {s: {v: [] for v in variants + ["torch"]} for s in settings}
    for _ in range(a.rounds):
        for k, b in settings:
            for v in variants:
                res[(k, b)][v].append(pearl_median(k, b, a.iters, a.train, fused=v))
            res[(k, b)]["torch"].append(torch_median(k, b, a.iters, a.train))
    what = "train step" if a.train else "query"
    names = [f"candle {what}, fused"] + [f"candle, PEARL_FUSED={v}" for v in variants[1:]]
    ratios = ["ratio fused"] + [f"ratio PEARL_FUSED={v}" for v in variants[1:]]
    head = [f"{n} (ms)" for n in names] + ["PyTorch eager (ms)"] + ratios
    print("| K | batch | " + " | ".join(head) + " |\n|" + "---|" * (2 + len(head)))
    for (k, b), r in res.items():
        med = {v: statistics.median(x) for v, x in r.items()}
        cells = [f"{med[v]:.1f}" for v in variants] + [f"{med['torch']:.1f}"] + [f"{med[v] / med['torch']:.2f}" for v in variants]
        print(f"| {k} | {b} | " + " | ".join(cells) + " |")
    print(f"\n1 thread each, {a.rounds} interleaved rounds, {a.iters} timed queries per run, H = 8, small preset shapes.")


if __name__ == "__main__":
    main()
