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

With `--latents DIR` (written by `pearl wm-eval --dump-latents DIR` on the same dataset) it
also asks what the world model's latents keep of that information: the hand position read
back from the codec's latent of the current frame, of the recorded future frames and from the
imagined future (RMS error in cm), and the chunk fitted from history + task + each latent,
with the current frame's latent as the control (the world model imagines from it). A dump
written with `--policy CKPT` also holds that policy's chunks: then it fits the policy's own
held-out residual from each latent (`--residual-only` prints just that table), which asks
whether the imagined future holds anything this policy does not already read.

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
    """Per frame: (history [P*S], future states [2*S], task one-hot, chunk [H*A], episode, row).

    Also returns the normalisation (lo, hi) and the current state of each row."""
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
    rows = np.array(rows)
    return (np.array(hist), np.array(fut), onehot[rows], np.array(chunk), ep[rows], rows, (lo, hi), st[rows])


def ridge(xtr, ytr, xte, lam):
    xtr = np.hstack([xtr, np.ones((len(xtr), 1))])
    xte = np.hstack([xte, np.ones((len(xte), 1))])
    if len(xtr) < xtr.shape[1]:
        # Fewer rows than features: the dual form, the same solution.
        return xte @ (xtr.T @ np.linalg.solve(xtr @ xtr.T + lam * np.eye(len(xtr)), ytr))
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
    ap.add_argument("--latents", default=None, help="a `pearl wm-eval --dump-latents` directory")
    ap.add_argument("--residual-only", action="store_true",
                    help="print only the policy-residual probe (a dump written with --policy)")
    ap.add_argument("--residual-pca", type=int, default=32,
                    help="principal components per latent in the policy-residual probe")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    d = load(a.dataset)
    hist, fut, task, chunk, ep, rows, (lo, hi), cur = features(d, a.history, a.horizon)
    eps = np.unique(ep)
    split = a.latents and os.path.exists(os.path.join(a.latents, "held_out.npy"))
    if split:
        # The dump's split (pearl's seeded one, as the world model and the policy were trained):
        # a world model imagines the episodes it trained on from memory, so only these are fair.
        h = read_npy(os.path.join(a.latents, "held_out.npy")) == 1
        held = np.unique(read_npy(os.path.join(a.latents, "episode_index.npy"))[h]).astype(ep.dtype)
    else:
        held = rng.choice(eps, size=max(1, len(eps) // 10), replace=False)
        if a.latents:
            print(f"warning: {a.latents} has no held_out.npy (an older dump): the held-out episodes are "
                  "drawn here and the world model may have trained on them")
    te = np.isin(ep, held)
    source = "the dump's split" if split else "drawn by --seed"
    print(f"{len(chunk)} frames, {len(eps)} episodes, {len(held)} held out ({source}); "
          f"chunk variance {chunk[te].var():.5f}")
    sets = {
        "history + task": np.hstack([hist, task]),
        "history + task + future state": np.hstack([hist, task, fut]),
        "future state + task (no history)": np.hstack([fut, task]),
    }
    for sd in a.future_noise:
        noisy = fut + rng.normal(scale=sd, size=fut.shape)
        sets[f"history + task + future state, noise std {sd}"] = np.hstack([hist, task, noisy])
    if a.residual_only:
        if not a.latents:
            raise SystemExit("--residual-only reads a latent dump: give --latents DIR")
        sets = {}
    else:
        print("| features | linear (ridge) | random ReLU features |\n|---|---|---|")
    for name, x in sets.items():
        lin = ((ridge(x[~te], chunk[~te], x[te], 1e-3) - chunk[te]) ** 2).mean()
        ftr, fte = relu_features(x[~te], x[te], a.width, rng)
        nl = ((ridge(ftr, chunk[~te], fte, 1.0) - chunk[te]) ** 2).mean()
        print(f"| {name} | {lin:.5f} | {nl:.5f} |")
    if a.latents:
        latent_probes(a, d, rows, te, ep, hist, task, chunk, fut, cur, lo, hi, rng)


def ridge_cv(xtr, ytr, xte, ep_tr, rng, lams=(1e-2, 1e-1, 1.0, 10.0, 100.0)):
    """Ridge with the penalty chosen on 10 % of the training episodes, refitted on all."""
    eps = np.unique(ep_tr)
    inner = np.isin(ep_tr, rng.choice(eps, size=max(1, len(eps) // 10), replace=False))
    errs = [((ridge(xtr[~inner], ytr[~inner], xtr[inner], lam) - ytr[inner]) ** 2).mean() for lam in lams]
    return ridge(xtr, ytr, xte, lams[int(np.argmin(errs))])


def read_npy(path):
    if not os.path.exists(path):
        raise SystemExit(f"{path} is missing: write it with `pearl wm-eval ... --dump-latents DIR`")
    return np.load(path)


def latent_probes(a, d, rows, te, ep, hist, task, chunk, fut, cur, lo, hi, rng):
    """What the codec / imagined latents keep of the hand position, and of the chunk."""
    key = {(int(e), int(f)): i for i, (e, f) in enumerate(zip(read_npy(os.path.join(a.latents, "episode_index.npy")),
                                                                 read_npy(os.path.join(a.latents, "frame_index.npy"))))}
    want = [(int(d["episode_index"][r]), int(d["frame_index"][r])) for r in rows]
    if a.residual_only:
        # A `--dump-held-out` dump holds the held-out episodes alone: probe the rows it has.
        have = np.array([k in key for k in want])
        if not have.any():
            raise SystemExit(f"{a.latents} has no latent for any row of {a.dataset}: dumped from another dataset?")
        want = [k for k, h in zip(want, have) if h]
        hist, task, ep = hist[have], task[have], ep[have]
    try:
        order = np.array([key[k] for k in want])
    except KeyError as e:
        raise SystemExit(f"{a.latents} has no latent for (episode, frame) {e}: dumped from another dataset?")
    lat = {n: read_npy(os.path.join(a.latents, f"{n}_latents.npy"))[order] for n in ("current", "future", "imagined")}
    # Normalised units -> cm for the hand's xyz (the first three state dims).
    to_cm = 100 * (hi[:3] - lo[:3]) / 2
    sdim = cur.shape[1]
    fut_xyz = np.hstack([fut[:, :3], fut[:, sdim:sdim + 3]])
    if a.residual_only:
        residual_probe(a, lat, hist, task, ep, order, rng)
        return

    def readout(name, x, y, per):
        ftr, fte = relu_features(x[~te], x[te], a.width, rng)
        nl = ridge_cv(ftr, y[~te], fte, ep[~te], rng)
        cm = lambda p: np.sqrt((((p - y[te]) * np.tile(to_cm, per)) ** 2).mean(0)).reshape(per, 3).mean(0)  # noqa: E731
        fmt = lambda p: " / ".join(f"{v:.2f}" for v in cm(p))  # noqa: E731
        print(f"| {name} | {fmt(ridge_cv(x[~te], y[~te], x[te], ep[~te], rng))} | {fmt(nl)} |")

    print(f"\nHand position read back (held-out RMS error in cm, x / y / z; the hand's range "
          f"{' / '.join(f'{v:.0f}' for v in 2 * to_cm)} cm)")
    print("| from | linear (ridge) | random ReLU features |\n|---|---|---|")
    readout("nothing (the mean)", np.zeros((len(cur), 1)), cur[:, :3], 1)
    readout("current frame: codec latent", lat["current"], cur[:, :3], 1)
    readout("future frames t+H, t+H+1: codec latent", lat["future"], fut_xyz, 2)
    readout("future frames: imagined latent", lat["imagined"], fut_xyz, 2)
    readout("future frames: history + task (no frame)", np.hstack([hist, task]), fut_xyz, 2)

    print("\nChunk from history + task + ... (held-out MSE)")
    print("| features | linear (ridge) | random ReLU features |\n|---|---|---|")
    # The current frame's rows are the control: the world model imagines from the current
    # frames, so its future adds information only where it beats them.
    for name, x in [("nothing more", np.hstack([hist, task])),
                    ("recorded future: codec latent", np.hstack([hist, task, lat["future"]])),
                    ("imagined future latent", np.hstack([hist, task, lat["imagined"]])),
                    ("current frame: codec latent", np.hstack([hist, task, lat["current"]])),
                    ("current frame + imagined future", np.hstack([hist, task, lat["current"], lat["imagined"]])),
                    ("current frame + recorded future", np.hstack([hist, task, lat["current"], lat["future"]]))]:
        lin = ((ridge_cv(x[~te], chunk[~te], x[te], ep[~te], rng) - chunk[te]) ** 2).mean()
        ftr, fte = relu_features(x[~te], x[te], a.width, rng)
        nl = ((ridge_cv(ftr, chunk[~te], fte, ep[~te], rng) - chunk[te]) ** 2).mean()
        print(f"| {name} | {lin:.5f} | {nl:.5f} |")
    residual_probe(a, lat, hist, task, ep, order, rng)


def pca(x, dim):
    """The leading `dim` principal components of x (fitted on x itself: no labels are used)."""
    xc = x - x.mean(0)
    if xc.shape[1] <= dim:
        return xc
    _, _, vt = np.linalg.svd(xc, full_matrices=False)
    return xc @ vt[:dim].T


def episode_cv(x, y, e, fit, folds, rng):
    """Held-out-by-episode predictions of y from x: each fold of episodes predicted by `fit`
    trained on the others."""
    split = np.array_split(rng.permutation(np.unique(e)), min(folds, len(np.unique(e))))
    pred = np.zeros_like(y)
    for f in split:
        t = np.isin(e, f)
        pred[t] = fit(x[~t], y[~t], x[t], e[~t])
    return pred


def residual_probe(a, lat, hist, task, ep, order, rng, folds=5):
    """Does a future hold what the policy misses? With a policy's chunks in the dump (`pearl
    wm-eval --policy CKPT --dump-latents DIR`): on the episodes the policy never trained on
    (`held_out.npy`), a linear correction of its residual (recorded - policy chunk, normalised
    units) from each feature set, cross-validated by episode, the ridge penalty chosen by an
    inner leave-episodes-out split (so "no correction" is always within reach). Latents enter as
    their leading principal components (`--residual-pca`): a few hundred held-out rows cannot fit
    thousands of latent values. A correction from what the policy already sees (history, task,
    current frame) measures what it leaves unread; one from the imagined future beyond that is
    what the refinement could add."""
    path = os.path.join(a.latents, "policy_chunks.npy")
    if not os.path.exists(path):
        return
    pol = read_npy(path)[order]
    rec = read_npy(os.path.join(a.latents, "action_chunks.npy"))[order]
    held = read_npy(os.path.join(a.latents, "held_out.npy"))[order] == 1
    if held.sum() == 0:
        raise SystemExit(f"{a.latents}: no held-out rows (held_out.npy)")
    r, e = (rec - pol)[held], ep[held]
    r_train = (rec - pol)[~held]
    lams = np.logspace(-1, 6, 15)

    def fit(xtr, ytr, xte, etr):
        inner = [((episode_cv(xtr, ytr, etr, lambda p, q, s, _: ridge(p, q, s, lam), folds,
                              np.random.default_rng(0)) - ytr) ** 2).mean() for lam in lams]
        return ridge(xtr, ytr, xte, lams[int(np.argmin(inner))])

    n_ep = len(np.unique(e))
    print(f"\nThe policy's held-out residual, corrected linearly from ... ({held.sum()} rows of "
          f"{n_ep} held-out episodes, {min(folds, n_ep)}-fold by episode; latents as "
          f"{a.residual_pca} principal components; normalised units)")
    # With the training episodes in the dump too, a second column fits the correction on their
    # residuals (many more rows; the policy fits them better than held-out ones) and scores it on
    # all held-out rows.
    train_fit = len(r_train) > 0
    print("| correction from | action MSE | change | fitted on the training episodes | change |\n"
          "|---|---|---|---|---|" if train_fit else "| correction from | action MSE | change |\n|---|---|---|")
    base = (r ** 2).mean()
    print(f"| nothing: the policy as it is | {base:.5f} | |" + (f" {base:.5f} | |" if train_fit else ""))
    z = lambda x: (x - x.mean(0)) / (x.std(0) + 1e-6)  # noqa: E731
    pc = {n: z(pca(v, a.residual_pca)) for n, v in lat.items()}
    seen = z(np.hstack([hist, task]))
    for name, x in [("a constant (the mean residual)", np.zeros((len(pol), 1))),
                    ("history + task", seen),
                    ("history + task + current frame latent", np.hstack([seen, pc["current"]])),
                    ("history + task + imagined future latent", np.hstack([seen, pc["imagined"]])),
                    ("history + task + current + imagined", np.hstack([seen, pc["current"], pc["imagined"]])),
                    ("history + task + recorded future latent", np.hstack([seen, pc["future"]]))]:
        m = ((r - episode_cv(x[held], r, e, fit, folds, rng)) ** 2).mean()
        row = f"| {name} | {m:.5f} | {100 * (m / base - 1):+.1f} % |"
        if train_fit:
            mt = ((r - fit(x[~held], r_train, x[held], ep[~held])) ** 2).mean()
            row += f" {mt:.5f} | {100 * (mt / base - 1):+.1f} % |"
        print(row)

if __name__ == "__main__":
    main()
