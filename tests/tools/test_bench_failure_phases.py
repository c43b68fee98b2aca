"""tools/bench_failure_phases.py: its per-step records agree with the observations."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import topic_rl  # noqa: F401  (Vulkan before sapien)

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

import bench_failure_phases as phases  # noqa: E402


@pytest.fixture(scope="module")
def fsail15():
    from topic_rl.envs import load_suite

    return load_suite(ROOT / "envs" / "fsail15.yaml")


def _reset(suite, name: str, seed: int = 3):
    from topic_rl.envs.factory import make_env

    env = make_env(suite.task(name), suite)
    td = env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, batch_size=[]))
    return env, td


def test_peg_step_is_the_head_in_the_hole_frame(fsail15):
    from mani_skill.utils.structs.pose import Pose

    env, td = _reset(fsail15, "PegInsertionSide")
    try:
        extra = td["observation", "extra"]
        step = phases.peg_step(td, env)
        # independently of the task's evaluate(): the peg's head from the observed poses
        peg = Pose.create_from_pq(extra["peg_pose"][:3][None], extra["peg_pose"][3:][None])
        hole = Pose.create_from_pq(extra["box_hole_pose"][:3][None], extra["box_hole_pose"][3:][None])
        offset = torch.zeros(1, 3)
        offset[0, 0] = extra["peg_half_size"][0]
        head = (hole.inv() * peg * Pose.create_from_pq(offset)).p[0]
        assert step["grasped"] is False
        assert step["radius"] == pytest.approx(float(extra["box_hole_radius"].reshape(-1)[0]), abs=1e-6)
        assert step["depth"] == pytest.approx(float(head[0]), abs=1e-4)
        assert step["lateral"] == pytest.approx(float(head[1:].abs().max()), abs=1e-4)
        assert step["entrance"] == pytest.approx(-float(extra["peg_half_size"][0]), abs=1e-6)
        assert step["depth"] < step["entrance"]  # the peg starts out of the hole
        summary = phases.peg_summary([step])
        assert summary["hole_radius_mm"] == pytest.approx(1000 * step["radius"])
    finally:
        env.close()


def test_plug_step_is_the_charger_goal_distance(fsail15):
    env, td = _reset(fsail15, "PlugCharger")
    try:
        extra = td["observation", "extra"]
        step = phases.plug_step(td, env)
        assert step["grasped"] is False
        assert step["dist"] == pytest.approx(float((extra["charger_pose"][:3] - extra["goal_pose"][:3]).norm()),
                                             abs=1e-4)
        assert step["dist"] > 5e-3  # not plugged in at reset
        far = {**step, "dist": step["dist"] + 0.1}
        assert phases.plug_summary([far, step])["closest_to_goal_mm"] == pytest.approx(1000 * step["dist"])
    finally:
        env.close()
