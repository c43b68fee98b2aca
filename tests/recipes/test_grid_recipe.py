"""recipes/grid.py end to end on the tiny suite: a Hydra multirun, then the report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _grid(out, tiny_suite_path, demo_cache, *overrides):
    env = {**os.environ, "TOPIC_RL_CACHE": str(demo_cache), "TQDM_DISABLE": "1"}
    cmd = [sys.executable, "recipes/grid.py", f"suite={tiny_suite_path}", f"out_root={out}",
           "method=finetune,topic", "shots=1", "seed=0", "train.steps=10", "train.batch_size=16",
           "session.steps=5", "session.batch_size=8", "policy.width=32", "policy.depth=1",
           "eval.episodes=1", "eval.repeats=1", "eval.num_workers=1", "logger.backend=csv", *overrides]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.slow  # two worker processes end to end (40 s): -m slow, for the default suite's time
def test_grid_runs_methods_on_local_workers_and_writes_the_report(tmp_path, tiny_suite_path, demo_cache):
    """Two jobs at once (the joblib launcher, hydra/launcher=local): the first to take the base
    session's lock trains it, the other waits and loads it."""
    out = tmp_path / "grid"
    proc = _grid(out, tiny_suite_path, demo_cache, "hydra/launcher=local")
    for method in ("finetune", "topic"):
        result = json.loads((out / method / "1shot" / "seed0" / "results.json").read_text())
        assert result["complete"] and result["method"] == method
        assert result["config"]["method"]["name"] == method
    bases = list((out / "base").iterdir())
    assert len(bases) == 1  # trained once, shared by both methods
    report = out / "report"
    for name in ("sessions_tiny_1shot.md", "sessions_tiny_1shot.tex", "curves_tiny_1shot.png",
                 "tasks_tiny_1shot_finetune.md", "heatmap_tiny_1shot_topic.png", "summary.json",
                 "similarity_tiny_1shot_topic.png"):
        assert (report / name).is_file(), name
    assert "| finetune |" in proc.stdout and "Average Acc." in proc.stdout
    trained = [json.loads((out / m / "1shot" / "seed0" / "results.json").read_text())["wall_times"][0]
               for m in ("finetune", "topic")]
    assert sum("shared_base" not in t for t in trained) == 1


@pytest.mark.slow
def test_local_workers_give_the_sequential_grids_matrices(tmp_path, tiny_suite_path, demo_cache):
    _grid(tmp_path / "serial", tiny_suite_path, demo_cache)
    _grid(tmp_path / "workers", tiny_suite_path, demo_cache, "hydra/launcher=local")
    for method in ("finetune", "topic"):
        a, b = (json.loads((tmp_path / run / method / "1shot" / "seed0" / "results.json").read_text())
                for run in ("serial", "workers"))
        assert a["acc_per_repeat"] == b["acc_per_repeat"], method


@pytest.mark.slow
def test_lambda_ablation_recipe_pairs_lambdas_and_writes_its_table(tmp_path, tiny_suite_path, demo_cache):
    env = {**os.environ, "TOPIC_RL_CACHE": str(demo_cache), "TQDM_DISABLE": "1"}
    out = tmp_path / "ablation"
    cmd = [sys.executable, "recipes/ablation.py", "--config-name", "ablation_lambda", f"suite={tiny_suite_path}",
           f"out_root={out}", "method.options.lambda1=0.2,0.5", "shots=1", "train.steps=10",
           "train.batch_size=16", "session.steps=5", "session.batch_size=8", "policy.width=32",
           "policy.depth=1", "eval.episodes=1", "eval.repeats=1", "eval.num_workers=1", "logger.backend="]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for lam, other in (("0.2", 0.8), ("0.5", 0.5)):
        result = json.loads((out / f"lambda1={lam}" / "1shot" / "seed0" / "results.json").read_text())
        assert result["strategy"]["lambda1"] == float(lam) and result["strategy"]["lambda2"] == other
    table = (out / "report" / "ablation.md").read_text()
    assert "| topic | 0.2 |" in table and "| topic | 0.5 |" in table
