"""Which Meta-World evaluation episodes a policy can be expected to solve from its demonstrations.

For each task, the goal (and object) position of every evaluation episode (`--eval-seed`, the
`pearl eval --sim-seed`) against those of the recorded demonstrations (`--train-seed`, the
recorder's `--seed`): the distance to the demonstrations' mean and to the nearest demonstration.
Given `pearl eval` JSON files (`--evals`), it also counts in how many of them each episode
succeeded. Usage:

    MUJOCO_GL=egl .venv/bin/python scripts/episode_difficulty.py --evals docs/figures/eval_metaworld_*.json
"""

import argparse
import glob
import json

import numpy as np

from pearl_sim.metaworld_env import MetaWorldSim

TASKS = ["reach-v3", "push-v3", "button-press-topdown-v3", "drawer-open-v3", "door-open-v3"]


def positions(task: str, seed: int, episodes: int) -> np.ndarray:
    """Per episode: the goal position, then the object's initial position where the task has one."""
    sim = MetaWorldSim(task, seed)
    rows = []
    for e in range(episodes):
        sim.reset(e)
        env = sim.env.unwrapped if hasattr(sim.env, "unwrapped") else sim.env
        goal = np.asarray(getattr(env, "_target_pos"), dtype=np.float64)
        obj = np.asarray(getattr(env, "obj_init_pos", np.zeros(3)), dtype=np.float64)
        rows.append(np.concatenate([goal, obj]))
    sim.close()
    return np.stack(rows)


def successes(paths: list[str], seed: int, episodes: int) -> tuple[dict, int]:
    """How many of the evaluation files (same sim seed and episodes) each episode succeeded in."""
    count, used = {}, 0
    for p in paths:
        d = json.load(open(p))
        cfg = d.get("config", {})
        if cfg.get("seed") != seed or cfg.get("episodes") != episodes:
            continue
        used += 1
        for task, v in d["tasks"].items():
            for ep in v["episodes"]:
                key = (task, ep["episode"])
                count[key] = count.get(key, 0) + int(bool(ep["success"]))
    return count, used


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--train-episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--evals", nargs="*", default=[], help="pearl eval JSON files (globs allowed)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    paths = [p for g in a.evals for p in sorted(glob.glob(g))]
    count, used = successes(paths, a.eval_seed, a.eval_episodes)
    out = {"evaluations": used, "tasks": {}}
    for task in a.tasks.split(","):
        train = positions(task, a.train_seed, a.train_episodes)
        ev = positions(task, a.eval_seed, a.eval_episodes)
        moving = np.ptp(train, axis=0) > 1e-6  # coordinates the task randomises
        mean = train[:, moving].mean(axis=0)
        rows = []
        for e, p in enumerate(ev):
            x = p[moving]
            rows.append({
                "episode": e,
                "to_mean_m": float(np.linalg.norm(x - mean)),
                "to_nearest_demo_m": float(np.min(np.linalg.norm(train[:, moving] - x, axis=1))),
                "successes": count.get((task, e), 0),
            })
        spread = float(np.mean(np.linalg.norm(train[:, moving] - mean, axis=1)))
        out["tasks"][task] = {"demo_spread_m": spread, "episodes": rows}
    if a.json:
        print(json.dumps(out, indent=1))
        return
    print(f"{used} evaluation files; distances over the coordinates each task randomises")
    for task, t in out["tasks"].items():
        print(f"\n{task} (demonstrations' mean distance to their mean: {t['demo_spread_m']:.3f} m)")
        print("episode | to mean (m) | to nearest demo (m) | successes")
        for r in t["episodes"]:
            print(f"{r['episode']:7d} | {r['to_mean_m']:.3f} | {r['to_nearest_demo_m']:.3f} | {r['successes']}/{used}")


if __name__ == "__main__":
    main()
