"""`pearl-sim record-metaworld`: scripted-expert demonstrations -> LeRobot v3.0 dataset."""

from __future__ import annotations

import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from .common import PearlSimError, Progress, episode_arrays, write_json
from .lerobot_writer import LeRobotWriter
from .metaworld_env import (
    ACTION_NAMES,
    DEFAULT_CAMERA,
    DEFAULT_GOAL_COLOR,
    GOAL_MARKER_RADIUS,
    MAX_EPISODE_STEPS,
    MAX_START_NOISE,
    PROPRIO_NAMES,
    MetaWorldSim,
    expert_policy_for,
    instruction_for,
)


def metaworld_features(image_size: int) -> dict[str, dict]:
    img = {"dtype": "image", "shape": [image_size, image_size, 3], "names": ["height", "width", "channels"]}
    return {
        "observation.images.image": dict(img),
        "observation.images.wrist_image": dict(img),
        "observation.state": {"dtype": "float32", "shape": [4], "names": list(PROPRIO_NAMES)},
        "action": {"dtype": "float32", "shape": [4], "names": list(ACTION_NAMES)},
    }


def run_expert_episode(sim: MetaWorldSim, policy, episode: int, max_steps: int, post_success_steps: int,
                       action_noise: float = 0.0, rng: np.random.Generator | None = None,
                       hand_offset: np.ndarray | None = None,
                       expert_labels: bool = False) -> tuple[dict[str, np.ndarray], bool]:
    """Roll out the scripted expert; frame t = (observation before the step, action taken at t)."""
    obs = sim.reset(episode, hand_offset)
    images, wrists, states, actions = [], [], [], []
    success_at = None
    for t in range(max_steps):
        frame = sim.observe()
        expert = np.asarray(policy.get_action(obs), dtype=np.float64)
        a = expert
        if action_noise > 0.0:
            assert rng is not None
            a = a + rng.normal(0.0, action_noise, size=a.shape)
        a = np.clip(a, -1.0, 1.0).astype(np.float32)  # what the env executes (it clips too)
        images.append(frame.image)
        wrists.append(frame.wrist_image)
        states.append(frame.state)
        # DART (Laskey et al. 2017): execute the noisy action, label the state with the expert's.
        actions.append(np.clip(expert, -1.0, 1.0).astype(np.float32) if expert_labels else a)
        obs, success, truncated = sim.step(a)
        if success and success_at is None:
            success_at = t
        if success_at is not None and t - success_at >= post_success_steps:
            break
        if truncated:
            break
    return episode_arrays(images, wrists, states, actions), success_at is not None


def record(tasks: list[str], episodes: int, seed: int, image_size: int, out: Path, camera: str = DEFAULT_CAMERA,
           max_steps: int = MAX_EPISODE_STEPS, post_success_steps: int = 10, max_attempts_factor: float = 2.0,
           action_noise: float = 0.0, overwrite: bool = False,
           goal_marker: float = GOAL_MARKER_RADIUS, goal_color: str = DEFAULT_GOAL_COLOR,
           start_noise: float = 0.0, expert_labels: bool = False) -> dict[str, Any]:
    if not tasks:
        raise PearlSimError("no tasks given")
    if episodes <= 0:
        raise PearlSimError("--episodes must be positive")
    if max_steps <= 0 or max_steps > MAX_EPISODE_STEPS:
        raise PearlSimError(f"--max-steps must be in [1, {MAX_EPISODE_STEPS}]")
    if action_noise < 0:
        raise PearlSimError("--action-noise must be >= 0")
    if expert_labels and action_noise == 0.0:
        raise PearlSimError("--expert-labels needs --action-noise > 0 (without noise they are the actions)")
    if not 0.0 <= start_noise <= MAX_START_NOISE:
        raise PearlSimError(f"--start-noise must be in [0, {MAX_START_NOISE}] m")
    instructions = {t: instruction_for(t, goal_color) for t in tasks}  # fail fast on unknown tasks
    policies = {t: expert_policy_for(t) for t in tasks}
    writer: LeRobotWriter | None = None
    report: dict[str, Any] = {"seed": seed, "image_size": image_size, "camera": camera, "goal_marker": goal_marker,
                              "goal_color": goal_color, "start_noise": start_noise,
                              "action_noise": action_noise, "expert_labels": expert_labels, "tasks": {}}
    t0 = time.time()
    total_steps = 0
    max_attempts = max(episodes, int(np.ceil(episodes * max_attempts_factor)))
    for task in tasks:
        sim = MetaWorldSim(task, seed, image_size=image_size, camera=camera, goal_marker=goal_marker,
                           goal_color=goal_color)
        try:
            if writer is None:
                writer = LeRobotWriter(out, fps=sim.fps, features=metaworld_features(image_size),
                                       robot_type="sawyer", overwrite=overwrite)
                report["fps"] = sim.fps
            rng = np.random.default_rng([seed, zlib.crc32(task.encode())]) if action_noise > 0 else None
            # Its own stream, so the action noise of a recording does not change with --start-noise.
            start_rng = np.random.default_rng([seed, zlib.crc32(task.encode()), 1]) if start_noise > 0 else None
            kept, attempts, failed, lengths = 0, 0, [], []
            bar = Progress(episodes, desc=f"record {task}")
            t_task = time.time()
            steps_task = 0
            while kept < episodes and attempts < max_attempts:
                offset = start_rng.uniform(-start_noise, start_noise, size=3) if start_rng is not None else None
                data, ok = run_expert_episode(sim, policies[task], attempts, max_steps, post_success_steps,
                                              action_noise, rng, offset, expert_labels)
                steps_task += len(data["action"])
                if ok:
                    writer.add_episode(data, instructions[task])
                    kept += 1
                    lengths.append(int(len(data["action"])))
                    bar.update(1, len=lengths[-1])
                else:
                    failed.append(attempts)
                attempts += 1
            bar.close()
            dt = time.time() - t_task
            total_steps += steps_task
            report["tasks"][task] = {
                "instruction": instructions[task],
                "kept": kept,
                "attempts": attempts,
                "failed_episode_ids": failed,
                "expert_success_rate": kept / attempts if attempts else None,
                "mean_length": float(np.mean(lengths)) if lengths else None,
                "env_steps": steps_task,
                "steps_per_s": steps_task / dt if dt > 0 else None,
            }
            if kept < episodes:
                print(f"warning: {task}: only {kept}/{episodes} successful episodes in {attempts} attempts",
                      file=sys.stderr)
        finally:
            sim.close()
    assert writer is not None
    info = writer.finalize()
    dt = time.time() - t0
    size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    report.update({
        "total_episodes": info["total_episodes"],
        "total_frames": info["total_frames"],
        "seconds": dt,
        "env_steps": total_steps,
        "steps_per_s": total_steps / dt if dt > 0 else None,
        "bytes": size,
    })
    write_json(report, Path(out) / "recording_report.json")
    return report
