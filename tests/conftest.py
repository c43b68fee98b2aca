"""Shared fixtures: a tiny real suite and its demos, generated once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

import topic_rl  # noqa: F401  (Vulkan before sapien)

torch.set_num_threads(1)
os.environ.setdefault("TQDM_DISABLE", "1")

TINY_SUITE = """
name: tiny
shots: [1, 2]
action_dim: 7
defaults:
  obs_mode: state_dict
  control_mode: pd_ee_delta_pose
  num_demos: 2
  demo_seed: 0
  demo_seed_budget: 20
  eval_seed: 1000000
  eval_episodes: 2
  eval_repeats: 1
  max_episode_steps: 150
tasks:
  - name: PushCube
    env_id: PushCube-v1
    split: base
    instruction: push the cube to the goal region
    paraphrases: [slide the cube onto the target, move the block to the goal, shove the cube to the goal]
  - name: PullCube
    env_id: PullCube-v1
    split: base
    instruction: pull the cube back to the goal region
    paraphrases: [drag the cube onto the target, pull the block to the goal, draw the cube in to the goal]
  - name: PickCube
    env_id: PickCube-v1
    split: incremental
    num_demos: 2
    instruction: pick up the cube and move it to the goal
    paraphrases: [grasp the cube and lift it, lift the block to the goal, take the cube to the target]
"""


@pytest.fixture(scope="session")
def tiny_suite_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("suite") / "tiny.yaml"
    path.write_text(TINY_SUITE)
    return path


@pytest.fixture(scope="session")
def tiny_suite(tiny_suite_path):
    from topic_rl.envs import load_suite

    return load_suite(tiny_suite_path)


@pytest.fixture(scope="session")
def demo_cache(tmp_path_factory, tiny_suite) -> Path:
    """Real planner demos for every tiny-suite task (about 15 s on 2 cores)."""
    from topic_rl.data.generate import generate_suite

    root = tmp_path_factory.mktemp("cache")
    generate_suite(tiny_suite, root, workers=2)
    return root
