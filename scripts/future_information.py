#!/usr/bin/env python3
"""How much does the future tell about the action chunk? A probe on a recorded dataset.

Fits the H-step action chunk of every frame t from what the policy sees (the proprio history
t-P+1..t, the task) with and without the recorded future state at t+H and t+H+1 (what the
world model's future frames show: where the hand and gripper are after the chunk), by ridge
regression on the raw features and on random ReLU features of them (a non-linear probe),
held-out episodes apart, and with the future state blurred by Gaussian noise (in the
normalised units, [-1, 1] over the 1-99 % range). The state is the information a perfect future carries about the
chunk; `pearl wm-eval --policy` measures what the policy extracts from the future frames.

    python scripts/future_information.py data/metaworld5g [--history 8] [--horizon 8]

Needs numpy and pyarrow (the simulator venv has both). Prints held-out chunk MSE in the
dataset's action units (Meta-World's are already in [-1, 1], the policy's normalised units).
"""

import argparse
import glob
import os

import numpy as np
import pyarrow.parquet as pq


def load(root):
    cols = ["observation.state", "action", "episode_index", "frame_index", "task_index"]
    files = sorted(glob.glob(os.path.join(root, "data", "*", "*.parquet")))
    if not files:
        raise SystemExit(f"{root}: no data/*/*.parquet (a LeRobot v3 dataset?)")
    tables = [pq.read_table(f, columns=cols).to_pydict() for f in files]
    out = {c: np.concatenate([np.asarray(t[c]) for t in tables]) for c in cols}
    return out


def features(d, history, horizon):
    """Per frame: (history [P*S], future states [2*S], task one-hot, chunk [H*A], episode)."""
    st, act, ep = d["observation.state"], d["action"], d["episode_index"]
    lo, hi = np.quantile(st, 0.01, axis=0), np.quantile(st, 0.99, axis=0)
    st = 2 * (st - lo) / np.maximum(hi - lo, 1e-8) - 1
    tasks = d["task_index"]
    onehot = np.eye(tasks.max() + 1)[tasks]
    hist, fut, chunk, rows = [], [], [], []
    for e in np.unique(ep):
        idx = np.flatnonzero(ep == e)
        idx = idx[np.argsort(d["frame_index"][idx])]
        n = len(idx)
        for t in range(n):
            # The loader's clamping (pearl_data::sample::sample_indices).
            h = [idx[max(t + k + 1 - history, 0)] for k in range(history)]
            c = [idx[min(t + k, n - 1)] for k in range(horizon)]
            f = [idx[min(t + horizon + k, n - 1)] for k in range(2)]
            hist.append(st[h].ravel())
            fut.append(st[f].ravel())
            chunk.append(act[c].ravel())
            rows.append(idx[t])
    return (np.array(hist), np.array(fut), onehot[rows], np.array(chunk), ep[rows])


def ridge(xtr, ytr, xte, lam):
    xtr = np.hstack([xtr, np.ones((len(xtr), 1))])
    xte = np.hstack([xte, np.ones((len(xte), 1))])
    w = np.linalg.solve(xtr.T @ xtr + lam * np.eye(xtr.shape[1]), xtr.T @ ytr)
    return xte @ w


def relu_features(xtr, xte, width, rng):
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    w = rng.normal(size=(xtr.shape[1], width)) / np.sqrt(xtr.shape[1])
    b = rng.normal(size=width)
    f = lambda x: np.maximum(((x - mu) / sd) @ w + b, 0)  # noqa: E731
    return f(xtr), f(xte)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--history", type=int, default=8)
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--width", type=int, default=2048, help="random ReLU features")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--future-noise", type=float, nargs="*", default=[0.05, 0.1, 0.2],
                    help="std of Gaussian noise on the normalised future state (a blurred future)")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    hist, fut, task, chunk, ep = features(load(a.dataset), a.history, a.horizon)
    eps = np.unique(ep)
    held = rng.choice(eps, size=max(1, len(eps) // 10), replace=False)
    te = np.isin(ep, held)
    print(f"{len(chunk)} frames, {len(eps)} episodes, {len(held)} held out; "
          f"chunk variance {chunk[te].var():.5f}")
    sets = {
        "history + task": np.hstack([hist, task]),
        "history + task + future state": np.hstack([hist, task, fut]),
        "future state + task (no history)": np.hstack([fut, task]),
    }
    for sd in a.future_noise:
        noisy = fut + rng.normal(scale=sd, size=fut.shape)
        sets[f"history + task + future state, noise std {sd}"] = np.hstack([hist, task, noisy])
    print("| features | linear (ridge) | random ReLU features |\n|---|---|---|")
    for name, x in sets.items():
        lin = ((ridge(x[~te], chunk[~te], x[te], 1e-3) - chunk[te]) ** 2).mean()
        ftr, fte = relu_features(x[~te], x[te], a.width, rng)
        nl = ((ridge(ftr, chunk[~te], fte, 1.0) - chunk[te]) ** 2).mean()
        print(f"| {name} | {lin:.5f} | {nl:.5f} |")


if __name__ == "__main__":
    main()
