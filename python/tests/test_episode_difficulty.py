"""scripts/episode_difficulty.py: success counts per evaluation episode, and goal distances that
are zero where the evaluation episodes are the demonstrations themselves."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

from conftest import requires_metaworld

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "episode_difficulty.py"


def load_script():
    spec = importlib.util.spec_from_file_location("episode_difficulty", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def write_eval(path: Path, seed: int, wins: dict) -> None:
    tasks = {t: {"episodes": [{"episode": e, "success": e in w} for e in range(3)]} for t, w in wins.items()}
    path.write_text(json.dumps({"config": {"seed": seed, "episodes": 3}, "tasks": tasks}))


def test_successes_count_matching_evaluations_only(tmp_path):
    mod = load_script()
    write_eval(tmp_path / "a.json", 1000, {"reach-v3": {0, 2}})
    write_eval(tmp_path / "b.json", 1000, {"reach-v3": {2}})
    write_eval(tmp_path / "c.json", 7, {"reach-v3": {0, 1, 2}})  # another sim seed: not counted
    count, used = mod.successes([str(p) for p in sorted(tmp_path.glob("*.json"))], 1000, 3)
    assert used == {"reach-v3": 2}
    assert [count.get(("reach-v3", e), 0) for e in range(3)] == [1, 0, 2]


@requires_metaworld
def test_demonstrations_are_their_own_nearest_and_goals_vary(tmp_path):
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--tasks", "reach-v3", "--train-seed", "0", "--train-episodes", "4",
         "--eval-seed", "0", "--eval-episodes", "4", "--json"],
        check=True, capture_output=True, text=True, env={"MUJOCO_GL": "egl", **os.environ},
    )
    rows = json.loads(out.stdout)["tasks"]["reach-v3"]["episodes"]
    assert len(rows) == 4
    assert all(r["to_nearest_demo_m"] < 1e-9 for r in rows)
    assert len({round(r["to_mean_m"], 6) for r in rows}) == 4  # the goals differ per episode
    reach = json.loads(out.stdout)["tasks"]["reach-v3"]
    assert reach["demo_spread_m"] > 0.01
    assert reach["positions"] == ["goal"]  # reach's puck is random too, but not part of the task
