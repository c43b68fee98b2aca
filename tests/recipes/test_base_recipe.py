"""recipes/base.py end to end on the tiny suite (a few training steps, one episode per task)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]


def test_base_recipe_writes_results(tmp_path, tiny_suite_path, demo_cache, monkeypatch):
    out = tmp_path / "run"
    env = {**os.environ, "TOPIC_RL_CACHE": str(demo_cache), "TQDM_DISABLE": "1"}
    cmd = [sys.executable, "recipes/base.py", f"suite={tiny_suite_path}", "train.steps=5",
           "train.batch_size=16", "policy.width=32", "policy.depth=1", "eval.episodes=1",
           "eval.repeats=1", "eval.num_workers=1", "train_seed_episodes=1", "logger.backend=csv", f"hydra.run.dir={out}"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "results.json").read_text())
    assert set(report["tasks"]) == {"PushCube", "PullCube"}  # the tiny suite's base tasks
    assert report["train"]["steps"] == 5 and (out / "policy.pt").is_file()
    assert report["mean_success"] == pytest.approx(sum(t["mean"] for t in report["tasks"].values()) / 2)
    assert all(0.0 <= t["train_seeds"] <= 1.0 for t in report["tasks"].values())
    assert report["config"]["train"]["action_norm"] is True
    assert "| **mean** |" in proc.stdout

    # read back for the analysis tools: the checkpoint's weights, and the policy settings the
    # checkpoint was trained under even after Hydra rewrote the folder's config (a refused rerun)
    monkeypatch.setenv("TOPIC_RL_CACHE", str(demo_cache))
    sys.path.insert(0, str(REPO / "recipes"))
    from utils import load_base_run

    config = out / ".hydra" / "config.yaml"
    config.write_text(config.read_text().replace("width: 32", "width: 64"))
    assert "width: 64" in config.read_text()
    cfg, suite, base, policy, trainer = load_base_run(out)
    assert cfg.policy.width == 32 and trainer.step == 5 and list(base.task_names) == ["PushCube", "PullCube"]
    stored = torch.load(out / "policy.pt", map_location="cpu", weights_only=False)["policy"]
    state = policy.state_dict()
    assert state.keys() == stored.keys()
    assert all(torch.equal(v, stored[k]) if torch.is_tensor(v) else v == stored[k] for k, v in state.items())
