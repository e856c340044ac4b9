"""PyTorch eager stand-in for the small PearlVLA preset's inference query, with the same layer
shapes and token counts as `pearl bench` (random weights; only the cost matters).

Prints one JSON line: {"k": K, "batch": B, "median_ms": ..., "p90_ms": ...}.
Usage: python torch_policy.py --k 4 --batch 1 --iters 10 [--threads 1] [--train]

`--train` times a supervised step instead (as `pearl bench --train`): LoRA rank 16 on the
backbone's linear layers with their base weights frozen (the towers' attention projections
have no adapter here), frozen world model with gradients flowing through it into the queries,
every PearlVLA module trainable; loss `25 * MSE(actions, target)`, backward, global-norm clip
1.0, `torch.optim.AdamW` (PyTorch's default single-tensor path, the fair eager baseline).
"""
import argparse
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Block(nn.Module):
    """Pre-LN self-attention + MLP (ViT / encoder layers)."""

    def __init__(self, d, heads, mlp, act="gelu"):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.fc1, self.fc2 = nn.Linear(d, mlp), nn.Linear(mlp, d)
        self.act = act

    def forward(self, x, mask=None):
        h = self.n1(x)
        x = x + self.attn(h, h, h, attn_mask=mask, need_weights=False)[0]
        h = self.fc1(self.n2(x))
        h = F.gelu(h, approximate="tanh") if self.act == "tanh" else F.gelu(h)
        return x + self.fc2(h)


class LlamaLayer(nn.Module):
    def __init__(self, d, heads, inter):
        super().__init__()
        self.h = heads
        self.qkv = nn.Linear(d, 3 * d, bias=False)
        self.o = nn.Linear(d, d, bias=False)
        self.gate, self.up = nn.Linear(d, inter, bias=False), nn.Linear(d, inter, bias=False)
        self.down = nn.Linear(inter, d, bias=False)
        self.n1, self.n2 = nn.RMSNorm(d, eps=1e-6), nn.RMSNorm(d, eps=1e-6)

    def forward(self, x, mask, cos, sin):
        b, t, d = x.shape
        q, k, v = self.qkv(self.n1(x)).view(b, t, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)

        def rope(u):
            u1, u2 = u.chunk(2, -1)
            return u * cos + torch.cat([-u2, u1], -1) * sin

        y = F.scaled_dot_product_attention(rope(q), rope(k), v, attn_mask=mask)
        x = x + self.o(y.transpose(1, 2).reshape(b, t, d))
        h = self.n2(x)
        return x + self.down(F.silu(self.gate(h)) * self.up(h))


class AdaLnBlock(nn.Module):
    """RefineNet / action-head / DiT-style block: 9-way AdaLN, self-attn, cross-attn, MLP."""

    def __init__(self, d, heads, cond, cross=True):
        super().__init__()
        self.mod = nn.Linear(cond, (9 if cross else 6) * d)
        self.sa = nn.MultiheadAttention(d, heads, batch_first=True)
        self.ca = nn.MultiheadAttention(d, heads, batch_first=True) if cross else None
        self.fc1, self.fc2 = nn.Linear(d, 4 * d), nn.Linear(4 * d, d)
        self.cross = cross

    def forward(self, x, c, mem=None):
        m = self.mod(F.silu(c)).unsqueeze(1).chunk(9 if self.cross else 6, -1)
        ln = lambda u: F.layer_norm(u, u.shape[-1:])
        h = ln(x) * (1 + m[1]) + m[0]
        x = x + m[2] * self.sa(h, h, h, need_weights=False)[0]
        i = 3
        if self.cross:
            h = ln(x) * (1 + m[4]) + m[3]
            x = x + m[5] * self.ca(h, mem, mem, need_weights=False)[0]
            i = 6
        h = ln(x) * (1 + m[i + 1]) + m[i]
        return x + m[i + 2] * self.fc2(F.gelu(self.fc1(h)))


class SmallPearl(nn.Module):
    def __init__(self):
        super().__init__()
        self.patch_d = nn.Conv2d(3, 64, 8, 8)
        self.patch_s = nn.Conv2d(3, 64, 8, 8)
        self.dino = nn.ModuleList([Block(64, 4, 256) for _ in range(2)])
        self.siglip = nn.ModuleList([Block(64, 4, 256, "tanh") for _ in range(2)])
        self.proj = nn.Sequential(nn.Linear(128, 512), nn.GELU(), nn.Linear(512, 128), nn.GELU(), nn.Linear(128, 128))
        self.prop_in, self.prop = nn.Linear(4, 64), Block(64, 4, 256)
        self.prop_out = nn.Linear(64, 128)
        self.embed = nn.Embedding(64, 128)
        self.meta = nn.Parameter(torch.randn(12, 128))
        self.llm = nn.ModuleList([LlamaLayer(128, 4, 344) for _ in range(4)])
        self.bottleneck = nn.Sequential(nn.LayerNorm(128), nn.Linear(128, 128))
        self.slots = nn.Parameter(torch.randn(4, 128))
        self.p_vis = nn.MultiheadAttention(128, 4, batch_first=True)
        self.p_plan = nn.MultiheadAttention(128, 4, batch_first=True)
        # The world query: 4 slots x (cond_dim / 4); cond_dim = 256 (global, the AdaLN part) +
        # 2048 (the current-frame latent, 2 views x 4 x 16 x 16; `UwmConfig::latent_condition`).
        self.q_out_v, self.q_out_p = nn.Linear(128, 576), nn.Linear(128, 576)
        # world model (`UwmConfig::small`): 40 tokens (4 action + 32 latent patches of 4 x 2 x 4 x 4
        # = 128 values, 16 per view + 4 registers), depth 2, width 128; AdaLN input 256 + 64
        self.cond_patch = nn.Linear(128, 128)
        self.act_in = nn.Sequential(nn.Linear(4, 512), nn.Mish(), nn.Linear(512, 128))
        self.wm_t = nn.Sequential(nn.Linear(128, 256), nn.Mish(), nn.Linear(256, 64))
        self.wm_in = nn.Linear(128, 128)
        self.wm_pos = nn.Parameter(torch.randn(1, 40, 128) * 0.02)
        self.wm_regs = nn.Parameter(torch.randn(1, 4, 128) * 0.02)
        self.dit = nn.ModuleList([AdaLnBlock(128, 4, 256 + 64, cross=False) for _ in range(2)])
        self.wm_head = nn.Linear(256 + 64, 2 * 128)
        self.wm_head_lin = nn.Linear(128, 128)
        self.wm_out = nn.Linear(128, 128)
        self.fe_in = nn.Linear(128, 128)
        self.fe_pos = nn.Parameter(torch.randn(1, 32, 128) * 0.02)
        self.fe_summary = nn.Parameter(torch.randn(1, 4, 128) * 0.02)
        self.fe = nn.ModuleList([Block(128, 4, 512) for _ in range(2)])
        self.refine = nn.ModuleList([AdaLnBlock(128, 4, 128) for _ in range(4)])
        self.refine_out = nn.Linear(128, 128)
        self.head = nn.ModuleList([AdaLnBlock(128, 4, 128) for _ in range(2)])
        self.queries = nn.Parameter(torch.randn(8, 128))
        self.head_out = nn.Linear(128, 4)

    def tower(self, patch, blocks, x, prefix):
        t = patch(x).flatten(2).transpose(1, 2)
        if prefix:
            t = torch.cat([torch.zeros(t.shape[0], prefix, t.shape[2]), t], 1)
        for b in blocks:
            t = b(t)
        return t[:, prefix:]

    def imagine(self, q, noise, action_noise):
        b = q.shape[0]
        glob = q[:, :256]
        # The current-frame latent (2 views x 4 x 16 x 16), its frame repeated over the patch's
        # 2 frames, cut into [2, 4, 4] patches: 32 tokens of 128 values.
        lat = q[:, 256:].reshape(b, 2, 4, 1, 16, 16).expand(-1, -1, -1, 2, -1, -1)
        lat = lat.reshape(b, 2, 4, 1, 2, 4, 4, 4, 4).permute(0, 1, 3, 5, 7, 2, 4, 6, 8).reshape(b, 32, 128)
        cond_tok = self.cond_patch(lat)
        act_tok = self.act_in(action_noise)
        regs = self.wm_regs.expand(b, -1, -1)
        x = noise
        for step in range(10):
            temb = torch.full((b, 128), float(step))
            c = torch.cat([glob, self.wm_t(temb)], -1)
            h = torch.cat([act_tok, self.wm_in(x) + cond_tok, regs], 1) + self.wm_pos
            for blk in self.dit:
                h = blk(h, c)
            shift, scale = self.wm_head(F.silu(c)).unsqueeze(1).chunk(2, -1)
            h = self.wm_head_lin(F.layer_norm(h, h.shape[-1:]) * (1 + scale) + shift)
            x0 = self.wm_out(h[:, 4:36])
            x = 0.9 * x0 + 0.1 * x  # the DDIM update's arithmetic is negligible next to the network
        return x

    def pool(self, attn, out, tokens):
        s = self.slots.unsqueeze(0).expand(tokens.shape[0], -1, -1)
        return out(attn(s, tokens, tokens, need_weights=False)[0]).flatten(1)

    def forward(self, images, proprio, text, k):
        b = images.shape[0]
        flat = images.flatten(0, 1)
        feats = torch.cat([self.tower(self.patch_d, self.dino, flat, 5), self.tower(self.patch_s, self.siglip, flat, 0)], -1)
        vis = self.proj(feats).view(b, -1, 128)
        prop = self.prop_out(self.prop(self.prop_in(proprio)))
        seq = torch.cat([self.embed(torch.ones(b, 1, dtype=torch.long)), vis, prop, self.embed(text), self.meta.expand(b, -1, -1)], 1)
        t = seq.shape[1]
        mask = torch.zeros(t, t)
        mask[: t - 12, t - 12:] = float("-inf")
        mask[t - 12:, t - 12:] = torch.triu(torch.full((12, 12), float("-inf")), 1)
        pos = torch.arange(t).float()
        inv = 1.0 / (10000 ** (torch.arange(0, 32, 2).float() / 32))
        ang = torch.cat([pos[:, None] * inv, pos[:, None] * inv], -1)
        cos, sin = ang.cos(), ang.sin()
        h = seq
        for layer in self.llm:
            h = layer(h, mask, cos, sin)
        z = self.bottleneck(h[:, -12:])
        z_vis, plan = z[:, :4], z[:, 4:]
        q_anchor = self.pool(self.p_vis, self.q_out_v, z_vis)
        noise, action_noise = torch.randn(b, 32, 128), torch.randn(b, 4, 4)
        for r in range(k):
            q = q_anchor + 0.1 * self.pool(self.p_plan, self.q_out_p, plan)
            o = self.imagine(q, noise, action_noise)
            s = torch.cat([self.fe_summary.expand(b, -1, -1), self.fe_in(o) + self.fe_pos], 1)
            for blk in self.fe:
                s = blk(s)
            s = F.layer_norm(s[:, :4], (128,))
            c = s.mean(1) + math.sin(r)
            mem = s  # RefineNet's memory is the future summary s_k (`RefineMemory::Future`)
            hh = plan
            for blk in self.refine:
                hh = blk(hh, c, mem)
            plan = plan + 0.1 * self.refine_out(hh)
        x = self.queries.expand(b, -1, -1)
        c = plan.mean(1)
        for blk in self.head:
            x = blk(x, c, plan)
        return self.head_out(x)


class LoRA(nn.Module):
    """A frozen `nn.Linear` plus a rank-r adapter (B initialised at zero, as in PEFT)."""

    def __init__(self, base, r=16):
        super().__init__()
        self.base = base
        for p in base.parameters():
            p.requires_grad_(False)
        self.a = nn.Parameter(torch.randn(r, base.in_features) * 0.01)
        self.b = nn.Parameter(torch.zeros(base.out_features, r))

    def forward(self, x):
        return self.base(x) + (x @ self.a.t()) @ self.b.t()


def add_lora(module):
    for name, child in module.named_children():
        if isinstance(child, nn.MultiheadAttention):
            continue  # its projections are read as raw weights by the fused kernel
        if isinstance(child, nn.Linear):
            setattr(module, name, LoRA(child))
        else:
            add_lora(child)


def sft_setup(m):
    """Freeze what Pearl's SFT freezes; return the trainable parameters."""
    for part in [m.patch_d, m.patch_s, m.dino, m.siglip, m.proj, m.llm, m.embed]:
        for p in part.parameters():
            p.requires_grad_(False)
    for part in [m.dino, m.siglip, m.proj, m.llm]:
        add_lora(part)
    for part in [m.cond_patch, m.act_in, m.wm_t, m.wm_in, m.dit, m.wm_head, m.wm_head_lin, m.wm_out]:
        for p in part.parameters():
            p.requires_grad_(False)
    return [p for p in m.parameters() if p.requires_grad]


def train_latencies(a):
    m = SmallPearl().train()
    params = sft_setup(m)
    opt = torch.optim.AdamW(params, lr=2e-4, weight_decay=0.01)
    imgs, prop, text = torch.rand(a.batch, 2, 3, 64, 64), torch.rand(a.batch, 8, 4), torch.randint(3, 60, (a.batch, 16))
    target = torch.randn(a.batch, 8, 4)
    lat = []
    for i in range(a.iters + 1):
        t = time.perf_counter()
        loss = 25.0 * F.mse_loss(m(imgs, prop, text, a.k), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if i >= 1:
            lat.append((time.perf_counter() - t) * 1e3)
    return lat


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.train:
        lat = sorted(train_latencies(a))
        print(json.dumps({"k": a.k, "batch": a.batch, "train": True, "median_ms": lat[len(lat) // 2],
                          "p90_ms": lat[math.ceil(0.9 * (len(lat) - 1))]}))
        return
    m = SmallPearl().eval()
    imgs, prop, text = torch.rand(a.batch, 2, 3, 64, 64), torch.rand(a.batch, 8, 4), torch.randint(3, 60, (a.batch, 16))
    lat = []
    with torch.inference_mode():
        for i in range(a.iters + 2):
            t = time.perf_counter()
            m(imgs, prop, text, a.k)
            if i >= 2:
                lat.append((time.perf_counter() - t) * 1e3)
    lat.sort()
    print(json.dumps({"k": a.k, "batch": a.batch, "median_ms": lat[len(lat) // 2], "p90_ms": lat[math.ceil(0.9 * (len(lat) - 1))]}))


if __name__ == "__main__":
    main()
