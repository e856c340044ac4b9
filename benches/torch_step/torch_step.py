#!/usr/bin/env python3
"""PyTorch eager (CPU) side of the training-step benchmark; mirrors
`crates/pearl-train/examples/step_bench.rs`.

A stack of 4 pre-LN encoder blocks (LayerNorm eps 1e-5 -> multi-head self-attention with separate
q/k/v/o projections -> residual -> LayerNorm -> Linear(d, 4d) -> exact GELU -> Linear(4d, d) ->
residual), MSE against a fixed random target, backward, torch.optim.AdamW(lr=1e-4,
weight_decay=0.01) step. Attention is written out (matmul, softmax, matmul) like pearl_nn's
`scaled_dot_product`; `--sdpa` uses F.scaled_dot_product_attention instead.

    python torch_step.py --threads 1 [--shape small|policy|all] [--iters 10] [--warmup 2]
                         [--fused] [--sdpa] [--json]
"""

import argparse
import json
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SHAPES = {
    "small": dict(d=128, t=24, b=32, heads=4),
    "policy": dict(d=768, t=8, b=1, heads=12),
}
LAYERS = 4


class Attention(nn.Module):
    def __init__(self, d, heads, sdpa):
        super().__init__()
        self.q_proj = nn.Linear(d, d)
        self.k_proj = nn.Linear(d, d)
        self.v_proj = nn.Linear(d, d)
        self.o_proj = nn.Linear(d, d)
        self.heads = heads
        self.sdpa = sdpa

    def forward(self, x):
        b, t, d = x.shape
        h = self.heads

        def split(y):
            return y.view(b, t, h, d // h).transpose(1, 2)

        q, k, v = split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x))
        if self.sdpa:
            y = F.scaled_dot_product_attention(q, k, v)
        else:
            att = (q * (1.0 / (d // h) ** 0.5)) @ k.transpose(2, 3)
            y = torch.softmax(att, dim=-1) @ v
        return self.o_proj(y.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    def __init__(self, d, heads, sdpa):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, eps=1e-5)
        self.attn = Attention(d, heads, sdpa)
        self.norm2 = nn.LayerNorm(d, eps=1e-5)
        self.fc1 = nn.Linear(d, 4 * d)
        self.fc2 = nn.Linear(4 * d, d)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


def run(name, cfg, args):
    torch.manual_seed(0)
    model = nn.Sequential(*[Block(cfg["d"], cfg["heads"], args.sdpa) for _ in range(LAYERS)])
    n_params = sum(p.numel() for p in model.parameters())
    x = torch.randn(cfg["b"], cfg["t"], cfg["d"])
    target = torch.randn(cfg["b"], cfg["t"], cfg["d"])
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01, fused=args.fused or None)
    fwd, bwd, stp, tot = [], [], [], []
    loss_v = 0.0
    for it in range(args.warmup + args.iters):
        t0 = time.perf_counter()
        loss = ((model(x) - target) ** 2).mean()
        loss_v = loss.item()
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if it >= args.warmup:
            fwd.append((t1 - t0) * 1e3)
            bwd.append((t2 - t1) * 1e3)
            stp.append((t3 - t2) * 1e3)
            tot.append((t3 - t0) * 1e3)
    impl = "torch" + ("-fused" if args.fused else "") + ("-sdpa" if args.sdpa else "")
    rec = dict(
        impl=impl, shape=name, d=cfg["d"], t=cfg["t"], b=cfg["b"], params=n_params,
        threads=torch.get_num_threads(), iters=args.iters,
        fwd_ms=statistics.median(fwd), bwd_ms=statistics.median(bwd),
        opt_ms=statistics.median(stp), step_ms=statistics.median(tot), loss=loss_v,
        torch=torch.__version__,
    )
    if args.json:
        print(json.dumps(rec), flush=True)
    else:
        print(
            f"{impl:12} {name:6} d={cfg['d']:<4} T={cfg['t']:<3} B={cfg['b']:<3} params={n_params:>9} "
            f"threads={rec['threads']}: fwd {rec['fwd_ms']:8.2f} ms  bwd {rec['bwd_ms']:8.2f} ms  "
            f"opt {rec['opt_ms']:8.2f} ms  step {rec['step_ms']:8.2f} ms",
            flush=True,
        )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--shape", default="all", choices=["all", *SHAPES])
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--fused", action="store_true", help="torch.optim.AdamW(fused=True)")
    ap.add_argument("--sdpa", action="store_true", help="F.scaled_dot_product_attention")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    for name, cfg in SHAPES.items():
        if args.shape in ("all", name):
            run(name, cfg, args)


if __name__ == "__main__":
    main()
