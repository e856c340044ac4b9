"""Interleaved A B A B: `pearl bench` (candle) vs the PyTorch eager stand-in with the same shapes.

Usage: .venv-bench/bin/python benches/torch_policy/run.py [--rounds 3] [--iters 10] [--train] [--composite]
Prints a Markdown table of median latencies (median over rounds) and the candle/PyTorch ratio.
`--train` compares supervised training steps (K = 4, batch 8 and 32; see torch_policy.py).
`--composite` adds Pearl with its fused CPU kernels off (`PEARL_FUSED=0`, the composite candle
expressions) as a third command in the same interleaving: the before / after of the fusion.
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


def pearl_median(k, b, iters, train=False, fused=True):
    cmd = [PEARL, "bench", "--k", str(k), "--horizon", "8", "--batch", str(b), "--iters", str(iters)] + (["--train"] if train else [])
    env = {**os.environ, "RAYON_NUM_THREADS": "1", "PEARL_FUSED": "1" if fused else "0"}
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
    a = ap.parse_args()
    settings = [(4, 8), (4, 32)] if a.train else SETTINGS
    res = {s: ([], [], []) for s in settings}
    for _ in range(a.rounds):
        for k, b in settings:
            res[(k, b)][0].append(pearl_median(k, b, a.iters, a.train))
            if a.composite:
                res[(k, b)][2].append(pearl_median(k, b, a.iters, a.train, fused=False))
            res[(k, b)][1].append(torch_median(k, b, a.iters, a.train))
    what = "train step" if a.train else "query"
    if a.composite:
        print(f"| K | batch | candle {what}, fused (ms) | candle, PEARL_FUSED=0 (ms) | PyTorch eager (ms) | ratio fused | ratio PEARL_FUSED=0 |\n|---|---|---|---|---|---|---|")
    else:
        print(f"| K | batch | candle {what} (ms) | PyTorch eager (ms) | ratio |\n|---|---|---|---|---|")
    for (k, b), (c, t, u) in res.items():
        mc, mt = statistics.median(c), statistics.median(t)
        if a.composite:
            mu = statistics.median(u)
            print(f"| {k} | {b} | {mc:.1f} | {mu:.1f} | {mt:.1f} | {mc / mt:.2f} | {mu / mt:.2f} |")
        else:
            print(f"| {k} | {b} | {mc:.1f} | {mt:.1f} | {mc / mt:.2f} |")
    print(f"\n1 thread each, {a.rounds} interleaved rounds, {a.iters} timed queries per run, H = 8, small preset shapes.")


if __name__ == "__main__":
    main()
