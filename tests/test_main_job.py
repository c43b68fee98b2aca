"""The main job end to end on the shipped mini suite, at tiny sizes (slow: over 10 minutes).

The same two steps as `make demo`: the demos, then the grid recipe with the demo config
(every method, 5 shots, two jobs at a time), only with a few training steps and one episode per task.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_mini_demos_and_grid(tmp_path):
    env = {**os.environ, "TOPIC_RL_CACHE": str(tmp_path / "cache"), "TQDM_DISABLE": "1"}
    out = tmp_path / "demo"
    steps = [
        ["tools/make_demos.py", "--suite", "envs/mini.yaml"],
        ["recipes/grid.py", "--config-name", "demo", "suite=mini", f"out_root={out}", "train.steps=20",
         "train.batch_size=32", "session.steps=5", "session.batch_size=16", "policy.width=32",
         "policy.depth=1", "eval.episodes=1", "logger.backend="],
    ]
    for cmd in steps:
        proc = subprocess.run([sys.executable, *cmd], cwd=REPO, env=env, capture_output=True,
                              text=True, timeout=3000)
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(list((tmp_path / "cache" / "demos").iterdir())) == 5
    assert "mini, 5-shot: accuracy (%)" in proc.stdout and "| joint (reference: all data) |" in proc.stdout
    assert "New tasks, in their session" in proc.stdout
    assert "Loading weights" not in proc.stdout + proc.stderr  # the jobs' output stays readable
    for method in ("finetune", "replay", "ewc", "sprompts", "tsp", "topic", "joint"):
        for shots in (5,):
            result = json.loads((out / method / f"{shots}shot" / "seed0" / "results.json").read_text())
            assert result["complete"] and len(result["acc_matrix"]) == 3
    assert (out / "report" / "sessions_mini_5shot.tex").is_file()
