"""`pearl-sim eval-metaworld`: closed-loop Meta-World v3 evaluation of a Pearl policy server.

The server is reached with the unmodified `openpi-client` package. Observations are built by
the same `MetaWorldSim` as the recorder (same cameras, orientation, resolution, proprio).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .common import (
    PearlSimError,
    Progress,
    close_policy,
    connect_policy,
    history_len_of,
    infer,
    save_video,
    state_window,
    write_json,
)
from .common import eval_summary, runs_summary  # the results JSON's summaries
from .metaworld_env import (
    DEFAULT_CAMERA,
    DEFAULT_GOAL_COLOR,
    GOAL_MARKER_RADIUS,
    MAX_EPISODE_STEPS,
    MetaWorldSim,
    expert_policy_for,
    instruction_for,
    proprio_from_obs,
)


def metaworld_request(frame, prompt: str, reset: bool, history: list[np.ndarray] | None = None) -> dict[str, Any]:
    req: dict[str, Any] = {
        "observation/image": frame.image,
        "observation/wrist_image": frame.wrist_image,
        "observation/state": frame.state.astype(np.float32),
        "prompt": prompt,
    }
    if history is not None:
        # The policy was trained on the states of consecutive env steps; a chunked client only
        # queries every few steps, so it sends the per-step history itself (oldest first).
        req["observation/state_history"] = np.stack(history).astype(np.float32)
    if reset:
        req["reset"] = True
    return req


def run_policy_episode(sim: MetaWorldSim, policy, prompt: str, episode: int, replan_steps: int, max_steps: int,
                       record_video: bool = False, history_len: int = 0, expert=None) -> dict[str, Any]:
    """One closed-loop episode. With `expert` (a scripted Meta-World policy), each query's first
    action is also compared with what the expert would do in the same state: the on-policy
    action error, which a held-out loss on the expert's own states cannot show."""
    sim.reset(episode)
    success, steps, queries, infer_ms = False, 0, 0, []
    expert_sq: list[float] = []
    closest = float("inf")  # Meta-World's success distance (`obj_to_target`): how near a failure came
    frames: list[np.ndarray] = []
    states: list[np.ndarray] = []
    while steps < max_steps and not success:
        frame = sim.observe()
        if record_video and not frames:
            frames.append(np.concatenate([frame.image, frame.wrist_image], axis=1))
        states.append(frame.state.astype(np.float32))
        history = state_window(states, history_len)
        t = time.perf_counter()
        chunk = infer(policy, metaworld_request(frame, prompt, reset=(queries == 0), history=history), 4)
        infer_ms.append((time.perf_counter() - t) * 1000.0)
        queries += 1
        if expert is not None:
            want = np.clip(np.asarray(expert.get_action(sim.last_obs), dtype=np.float64), -1.0, 1.0)
            expert_sq.append(float(np.mean((np.clip(chunk[0], -1.0, 1.0) - want) ** 2)))
        n = len(chunk) if replan_steps <= 0 else min(replan_steps, len(chunk))
        for i, a in enumerate(chunk[:n]):
            raw, ok, truncated = sim.step(a)
            steps += 1
            closest = min(closest, float(sim.last_info.get("obj_to_target", float("inf"))))
            if i < n - 1:
                states.append(proprio_from_obs(raw))
            if record_video:
                f = sim.observe()
                frames.append(np.concatenate([f.image, f.wrist_image], axis=1))
            if ok:
                success = True
                break
            if truncated or steps >= max_steps:
                break
    return {"episode": episode, "success": success, "steps": steps, "queries": queries,
            "mean_infer_ms": float(np.mean(infer_ms)) if infer_ms else None,
            "min_obj_to_target": closest if np.isfinite(closest) else None,
            "expert_action_mse": float(np.mean(expert_sq)) if expert_sq else None, "frames": frames}


def evaluate(host: str, port: int, tasks: list[str], episodes: int, seed: int, image_size: int, replan_steps: int,
             out: Path, video_dir: Path | None = None, camera: str = DEFAULT_CAMERA,
             max_steps: int = MAX_EPISODE_STEPS, goal_marker: float = GOAL_MARKER_RADIUS,
             goal_color: str = DEFAULT_GOAL_COLOR) -> dict[str, Any]:
    if not tasks:
        raise PearlSimError("no tasks given")
    if max_steps <= 0 or max_steps > MAX_EPISODE_STEPS:
        raise PearlSimError(f"--max-steps must be in [1, {MAX_EPISODE_STEPS}]")
    prompts = {t: instruction_for(t, goal_color) for t in tasks}
    experts = {t: expert_policy_for(t) for t in tasks}
    policy = connect_policy(host, port)
    try:
        metadata = policy.get_server_metadata()
        results: dict[str, Any] = {
            "benchmark": "metaworld-v3",
            "server": {"host": host, "port": port, "metadata": _plain(metadata)},
            "config": {"tasks": tasks, "episodes": episodes, "seed": seed, "image_size": image_size, "camera": camera,
                       "goal_marker": goal_marker, "goal_color": goal_color, "replan_steps": replan_steps, "max_steps": max_steps},
            "tasks": {},
        }
        t0 = time.time()
        for task in tasks:
            sim = MetaWorldSim(task, seed, image_size=image_size, camera=camera, goal_marker=goal_marker,
                               goal_color=goal_color)
            eps = []
            bar = Progress(episodes, desc=f"eval {task}")
            try:
                for e in range(episodes):
                    r = run_policy_episode(sim, policy, prompts[task], e, replan_steps, max_steps,
                                           record_video=video_dir is not None,
                                           history_len=history_len_of(metadata), expert=experts[task])
                    frames = r.pop("frames")
                    if video_dir is not None:
                        p = save_video(frames, Path(video_dir) / f"{task}_ep{e:03d}_{'ok' if r['success'] else 'fail'}",
                                       fps=sim.fps // 4)
                        r["video"] = str(p) if p else None
                    eps.append(r)
                    bar.update(1, ok=sum(x["success"] for x in eps))
            finally:
                bar.close()
                sim.close()
            results["tasks"][task] = {"instruction": prompts[task], **runs_summary(eps), "episodes": eps}
            write_json(results, out)  # partial results survive a crash
        results["summary"] = eval_summary(results["tasks"], time.time() - t0)
        write_json(results, out)
        return results
    finally:
        close_policy(policy)


def _plain(x: Any) -> Any:
    """Make server metadata JSON-serialisable (numpy arrays, bytes)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, bytes):
        return x.decode("utf-8", "replace")
    return x
