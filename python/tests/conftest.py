import importlib.util
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # pearl_sim without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))  # fake_policy_server


def has_module(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


requires_metaworld = pytest.mark.skipif(not has_module("metaworld"), reason="metaworld not installed")
requires_libero = pytest.mark.skipif(not has_module("libero"), reason="LIBERO not installed")
