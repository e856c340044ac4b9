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
# The positions that define an episode of the task: reach's puck is drawn at random too but plays
# no part; button, drawer and door place their goal at a fixed offset from the object.
TASK_POSITIONS = {"reach-v3": ("goal",), "push-v3": ("goal", "object")}
DEFAULT_POSITIONS = ("object",)


def positions(task: str, seed: int, episodes: int) -> np.ndarray:
    """Per episode: the task's positions (`TASK_POSITIONS`): the goal and / or the object's initial one."""
    sim = MetaWorldSim(task, seed)
    rows = []
    for e in range(episodes):
        sim.reset(e)
        env = sim.env.unwrapped if hasattr(sim.env, "unwrapped") else sim.env
        named = {"goal": env._target_pos, "object": getattr(env, "obj_init_pos", np.zeros(3))}
        keys = TASK_POSITIONS.get(task, DEFAULT_POSITIONS)
        rows.append(np.concatenate([np.asarray(named[k], dtype=np.float64) for k in keys]))
    sim.close()
    return np.stack(rows)


def successes(paths: list[str], seed: int, episodes: int) -> tuple[dict, dict]:
    """How many of the evaluation files (same sim seed and episodes) each episode succeeded in,
    and how many of them evaluated each task."""
    count, used = {}, {}
    for p in paths:
        d = json.load(open(p))
        cfg = d.get("config", {})
        if cfg.get("seed") != seed or cfg.get("episodes") != episodes:
            continue
        for task, v in d["tasks"].items():
            used[task] = used.get(task, 0) + 1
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
    out = {"evaluation_files": len(paths), "tasks": {}}
    for task in a.tasks.split(","):
        train = positions(task, a.train_seed, a.train_episodes)
        ev = positions(task, a.eval_seed, a.eval_episodes)
        moving = np.ptp(train, axis=0) > 1e-6  # the coordinates the task randomises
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
        out["tasks"][task] = {
            "positions": list(TASK_POSITIONS.get(task, DEFAULT_POSITIONS)),
            "evaluations": used.get(task, 0),
            "demo_spread_m": spread,
            "episodes": rows,
        }
    if a.json:
        print(json.dumps(out, indent=1))
        return
    print(f"{len(paths)} evaluation files given; distances over the randomised coordinates of each task's positions")
    for task, t in out["tasks"].items():
        used = t["evaluations"]
        print(f"\n{task} ({'+'.join(t['positions'])}; demonstrations' mean distance to their mean:"
              f" {t['demo_spread_m']:.3f} m; {used} evaluations)")
        print("episode | to mean (m) | to nearest demo (m) | successes")
        for r in t["episodes"]:
            print(f"{r['episode']:7d} | {r['to_mean_m']:.3f} | {r['to_nearest_demo_m']:.3f} | {r['successes']}/{used}")


if __name__ == "__main__":
    main()
