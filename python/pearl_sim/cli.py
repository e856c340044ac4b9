"""`pearl-sim` command line: record-metaworld, record-libero, eval-metaworld, eval-libero, filmstrip."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .common import PearlSimError, parse_list
from .metaworld_env import DEFAULT_GOAL_COLOR, GOAL_COLORS, GOAL_MARKER_RADIUS

DEFAULT_RECORD_TASKS = "reach-v3,push-v3,button-press-topdown-v3,drawer-open-v3,door-open-v3"
DEFAULT_EVAL_SEED = 1000  # recording uses seed 0 by default: MT1 goal sets of different seeds are disjoint


def _positive_int(s: str) -> int:
    v = int(s)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {s}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pearl-sim", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("record-metaworld", help="record scripted-expert demonstrations as a LeRobot v3.0 dataset")
    r.add_argument("--tasks", default=DEFAULT_RECORD_TASKS, help="comma-separated Meta-World v3 task names")
    r.add_argument("--episodes", type=_positive_int, default=20, help="successful episodes to keep per task")
    r.add_argument("--seed", type=int, default=0, help="MT1 seed of the deterministic goal list")
    r.add_argument("--image-size", type=_positive_int, default=64)
    r.add_argument("--camera", default="corner", help="third-person camera (corner, corner2, corner3, corner4, topview)")
    r.add_argument("--goal-marker", type=float, default=GOAL_MARKER_RADIUS,
                   help="rendered radius of the goal marker in m (Meta-World's own: 0.02; visual only)")
    r.add_argument("--goal-color", choices=sorted(GOAL_COLORS), default=DEFAULT_GOAL_COLOR,
                   help="goal marker colour (green: reach's red goal in the other tasks' green; visual only)")
    r.add_argument("--max-steps", type=_positive_int, default=500)
    r.add_argument("--post-success-steps", type=int, default=10, help="steps recorded after the first success")
    r.add_argument("--max-attempts-factor", type=float, default=2.0, help="give up on a task after factor x episodes attempts")
    r.add_argument("--action-noise", type=float, default=0.0, help="Gaussian std added to expert actions (seeded)")
    r.add_argument("--start-noise", type=float, default=0.0,
                   help="move the hand's start by uniform [-S, S] m per axis (seeded); the hand's path then no "
                        "longer tells the goal, so the policy must see it")
    r.add_argument("--expert-labels", action="store_true",
                   help="with --action-noise: record the expert's own action as the label of each state while "
                        "executing the noisy one (DART); default: the executed action")
    r.add_argument("--out", required=True, type=Path)
    r.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")

    rl = sub.add_parser("record-libero", help="record scripted LIBERO pick-and-place episodes as a LeRobot v3.0 dataset")
    rl.add_argument("--suite", default="libero_object",
                    help="LIBERO suite; every chosen task needs an (In obj container) or (On obj obj) goal")
    rl.add_argument("--tasks", default=None, help="task ids: a range 0-9, a list 0,3,5 or both (default: all)")
    rl.add_argument("--episodes", type=int, default=20, help="successful episodes to keep per task")
    rl.add_argument("--seed", type=int, default=0, help="attempt a resets with env.seed(seed * 100003 + a)")
    rl.add_argument("--image-size", type=int, default=64, help="stored image size (rendered at 256, rotated, resized)")
    rl.add_argument("--max-steps", type=int, default=None, help="steps per episode after the 10 no-ops (default: OFT's budget, 280)")
    rl.add_argument("--post-success-steps", type=int, default=10, help="steps recorded after the first success")
    rl.add_argument("--max-attempts-factor", type=float, default=2.0, help="give up on a task after factor x episodes attempts")
    rl.add_argument("--action-noise", type=float, default=0.0, help="Gaussian std added to the expert's xyz actions (seeded)")
    rl.add_argument("--full-render", action="store_true", help="keep MuJoCo anti-aliasing and reflections (slower)")
    rl.add_argument("--keep-failures", action="store_true",
                    help="keep every episode, solved or not (world-model video, not demonstrations)")
    rl.add_argument("--out", required=True, type=Path)
    rl.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    rl.add_argument("--resume", action="store_true",
                    help="keep the finished tasks of an interrupted run (OUT.parts/) and record the rest")

    e = sub.add_parser("eval-metaworld", help="evaluate a policy server on Meta-World v3")
    e.add_argument("--host", default="127.0.0.1")
    e.add_argument("--port", type=int, default=8000)
    e.add_argument("--connect-timeout", type=float, default=60.0, help="seconds to wait for the server to come up")
    e.add_argument("--tasks", default=DEFAULT_RECORD_TASKS)
    e.add_argument("--episodes", type=_positive_int, default=10, help="episodes per task")
    e.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED, help="MT1 seed (default disjoint from recording's 0)")
    e.add_argument("--image-size", type=_positive_int, default=64)
    e.add_argument("--camera", default="corner")
    e.add_argument("--goal-marker", type=float, default=GOAL_MARKER_RADIUS,
                   help="rendered radius of the goal marker in m; the recording's (Meta-World's own: 0.02)")
    e.add_argument("--goal-color", choices=sorted(GOAL_COLORS), default=DEFAULT_GOAL_COLOR,
                   help="goal marker colour; the recording's")
    e.add_argument("--replan-steps", type=int, default=0, help="actions executed per chunk (0 = the whole chunk)")
    e.add_argument("--max-steps", type=_positive_int, default=500)
    e.add_argument("--out", required=True, type=Path)
    e.add_argument("--video-dir", type=Path, default=None)

    lb = sub.add_parser("eval-libero", help="evaluate a policy server on LIBERO with OpenVLA-OFT's protocol")
    lb.add_argument("--host", default="127.0.0.1")
    lb.add_argument("--port", type=int, default=8000)
    lb.add_argument("--connect-timeout", type=float, default=60.0, help="seconds to wait for the server to come up")
    lb.add_argument("--suite", default="libero_object", choices=["libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"])
    lb.add_argument("--tasks", default=None, help="comma-separated task ids (default: all tasks of the suite)")
    lb.add_argument("--trials", type=_positive_int, default=50, help="trials per task (initial states 0..N-1)")
    lb.add_argument("--resize", type=int, default=0, help="image size sent to the server (0 = from server metadata, else 224)")
    lb.add_argument("--replan-steps", type=int, default=0, help="actions executed per chunk (0 = the whole chunk)")
    lb.add_argument("--env-seed", type=int, default=0, help="env.seed() as OFT (0)")
    lb.add_argument("--max-steps", type=_positive_int, default=None, help="override the suite's step budget (smoke tests only; not OFT)")
    lb.add_argument("--full-render", action="store_true", help="keep MuJoCo anti-aliasing and reflections (slower, ~4x)")
    lb.add_argument("--out", required=True, type=Path)
    lb.add_argument("--video-dir", type=Path, default=None)

    f = sub.add_parser("filmstrip", help="rollout videos -> a contact-sheet PNG (and a small tiled GIF) to commit")
    f.add_argument("videos", nargs="+", type=Path, help="GIFs written by `pearl eval --video-dir`")
    f.add_argument("--out", required=True, type=Path, help="contact-sheet PNG: one row of frames per video")
    f.add_argument("--frames", type=_positive_int, default=8, help="evenly spaced frames per row")
    f.add_argument("--size", type=_positive_int, default=96, help="px per frame in the PNG")
    f.add_argument("--gif", type=Path, default=None, help="also write the videos side by side as one GIF")
    f.add_argument("--gif-size", type=_positive_int, default=128, help="px per tile in the GIF")
    f.add_argument("--gif-stride", type=_positive_int, default=4, help="keep every n-th frame in the GIF")
    f.add_argument("--fps", type=_positive_int, default=10)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    try:
        if args.cmd == "record-metaworld":
            from .record_metaworld import record

            rep = record(parse_list(args.tasks), args.episodes, args.seed, args.image_size, args.out,
                         camera=args.camera, goal_marker=args.goal_marker, goal_color=args.goal_color,
                         max_steps=args.max_steps,
                         post_success_steps=args.post_success_steps,
                         max_attempts_factor=args.max_attempts_factor, action_noise=args.action_noise,
                         start_noise=args.start_noise, expert_labels=args.expert_labels,
                         overwrite=args.overwrite)
            print(json.dumps({k: v for k, v in rep.items() if k != "tasks"}, indent=1))
            for t, r in rep["tasks"].items():
                print(f"{t}: kept {r['kept']}/{r['attempts']} attempts, mean length {r['mean_length']}, "
                      f"{r['steps_per_s']:.1f} steps/s")
        elif args.cmd == "record-libero":
            from .record_libero import record as record_libero

            rep = record_libero(args.suite, args.tasks, args.episodes, args.seed, args.image_size, args.out,
                                max_steps=args.max_steps, post_success_steps=args.post_success_steps,
                                max_attempts_factor=args.max_attempts_factor, action_noise=args.action_noise,
                                fast_render=not args.full_render, overwrite=args.overwrite,
                                keep_failures=args.keep_failures, resume=args.resume)
            print(json.dumps(rep, indent=1))
            for t, r in rep["tasks"].items():
                print(f"task {t}: kept {r['kept']}/{rep['episodes_per_task']} ({r['successes']}/{r['attempts']} attempts "
                      f"succeeded), mean length {r['mean_length']}, {r['steps_per_s']:.1f} steps/s", file=sys.stderr)
            if rep["incomplete_tasks"]:
                print(f"warning: tasks {rep['incomplete_tasks']} got fewer than {rep['episodes_per_task']} episodes",
                      file=sys.stderr)
        elif args.cmd == "eval-metaworld":
            from .eval_metaworld import evaluate

            os.environ["PEARL_CONNECT_TIMEOUT"] = str(args.connect_timeout)

            res = evaluate(args.host, args.port, parse_list(args.tasks), args.episodes, args.seed, args.image_size,
                           args.replan_steps, args.out, video_dir=args.video_dir, camera=args.camera,
                           goal_marker=args.goal_marker, goal_color=args.goal_color,
                           max_steps=args.max_steps)
            print(json.dumps(res["summary"], indent=1))
        elif args.cmd == "eval-libero":
            from .eval_libero import evaluate

            os.environ["PEARL_CONNECT_TIMEOUT"] = str(args.connect_timeout)

            task_ids = [int(x) for x in parse_list(args.tasks)] if args.tasks else None
            res = evaluate(args.host, args.port, args.suite, task_ids, args.trials, args.out, resize=args.resize,
                           replan_steps=args.replan_steps, env_seed=args.env_seed, fast_render=not args.full_render,
                           video_dir=args.video_dir, max_steps=args.max_steps)
            print(json.dumps(res["summary"], indent=1))
        elif args.cmd == "filmstrip":
            from .filmstrip import filmstrip

            print(json.dumps(filmstrip(args.videos, args.out, frames=args.frames, size=args.size, gif=args.gif,
                                       gif_size=args.gif_size, gif_stride=args.gif_stride, fps=args.fps), indent=1))
    except PearlSimError as e:
        print(f"pearl-sim: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pearl-sim: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
