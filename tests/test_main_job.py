"""The main job's pieces end to end on the shipped mini suite (slow: about 2 minutes)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_mini_demos_and_sessions(tmp_path):
    env = {**os.environ, "TOPIC_RL_CACHE": str(tmp_path)}
    for cmd in (["tools/make_demos.py", "--suite", "envs/mini.yaml"],
                ["tools/session_summary.py", "--suite", "envs/mini.yaml"]):
        out = subprocess.run([sys.executable, *cmd], cwd=REPO, env=env, capture_output=True,
                             text=True, timeout=1500)
        assert out.returncode == 0, out.stderr[-2000:]
    assert "| 1 | StackCube | 5 |" in out.stdout  # 5-shot session 1
    assert "| 1 | StackCube | 1 |" in out.stdout  # 1-shot session 1
    assert len(list((tmp_path / "demos").iterdir())) == 5
