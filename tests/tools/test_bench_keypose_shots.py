"""tools/bench_keypose_shots.py on the tiny suite: which weights a session trains."""

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]


def test_weights_head_trains_the_head_alone_and_the_rest_stays_at_its_start(tmp_path, tiny_suite_path, tiny_suite,
                                                                             demo_cache):
    sys.path.insert(0, str(REPO / "recipes"))
    from utils import make_cfg_policy, saved_policy_config

    from topic_rl.modules.policy import policy_weight_names
    from topic_rl.modules.text import FrozenTextEncoder

    small = ["policy.width=32", "policy.depth=1"]
    env = {**os.environ, "TOPIC_RL_CACHE": str(demo_cache), "TQDM_DISABLE": "1"}
    cmd = [sys.executable, "tools/bench_keypose_shots.py", "--suite", str(tiny_suite_path), "--task", "PushCube",
           "--shots", "1", "--steps", "4", "--batch-size", "8", "--warmup", "1", "--episodes", "1",
           "--weights", "head", "--save-policy", str(tmp_path / "p.pt"), *[f"--override={o}" for o in small]]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["weights"] == "head" and out["gripper_weight"] == 1.0  # from scratch: the base session's weight

    trained = torch.load(tmp_path / "p.pt", weights_only=False)["policy"]
    start = make_cfg_policy(saved_policy_config(None, ["seed=0", *small]), tiny_suite, FrozenTextEncoder())
    head = set(policy_weight_names(start, "head"))
    moved = {name for name, p in start.named_parameters() if not torch.equal(p.detach(), trained[name])}
    assert moved and moved <= head  # the head trained, nothing before it moved
