"""tools/bench_failure_phases.py: its per-step records agree with the observations, and its
summaries pick the steps they describe."""

from __future__ import annotations

import math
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


def _pose(raw):
    from mani_skill.utils.structs.pose import Pose

    return Pose.create_from_pq(raw[:3][None], raw[3:][None])


def test_peg_step_is_the_head_in_the_hole_frame(fsail15):
    from mani_skill.utils.structs.pose import Pose

    env, td = _reset(fsail15, "PegInsertionSide")
    try:
        extra = td["observation", "extra"]
        step = phases.peg_step(td, env)
        # independently of the task's evaluate(): the peg's head and axis from the observed poses
        rel = _pose(extra["box_hole_pose"]).inv() * _pose(extra["peg_pose"])
        offset = torch.zeros(1, 3)
        offset[0, 0] = extra["peg_half_size"][0]
        head = (rel * Pose.create_from_pq(offset)).p[0]
        axis = rel.to_transformation_matrix()[0, :3, 0]
        assert step["grasped"] is False
        radius = float(extra["box_hole_radius"].reshape(-1)[0])
        assert step["radius"] == pytest.approx(radius, abs=1e-6)
        assert step["clearance"] == pytest.approx(radius - float(extra["peg_half_size"][1]), abs=1e-6)
        assert step["depth"] == pytest.approx(float(head[0]), abs=1e-4)
        assert step["lateral"] == pytest.approx(float(head[1:].abs().max()), abs=1e-4)
        assert step["tilt_deg"] == pytest.approx(math.degrees(math.acos(float(axis[0]))), abs=0.05)
        assert step["depth"] < step["entrance"] < 0  # the peg starts out of the box
    finally:
        env.close()


def test_plug_step_is_the_charger_in_the_goal_frame(fsail15):
    env, td = _reset(fsail15, "PlugCharger")
    try:
        extra = td["observation", "extra"]
        step = phases.plug_step(td, env)
        rel = (_pose(extra["goal_pose"]).inv() * _pose(extra["charger_pose"])).p[0]
        assert step["grasped"] is False
        assert step["dist"] == pytest.approx(float((extra["charger_pose"][:3] - extra["goal_pose"][:3]).norm()),
                                             abs=1e-4)
        assert step["dist"] > 5e-3  # not plugged in at reset
        assert step["axial"] == pytest.approx(float(rel[0]), abs=1e-4)
        # the goal frame is rigid: the two components make up the distance
        assert math.hypot(step["axial"], step["off_axis"]) == pytest.approx(step["dist"], abs=1e-4)
    finally:
        env.close()


def _peg(depth, lateral, tilt=0.0):
    return {"grasped": True, "depth": depth, "lateral": lateral, "radius": 0.02, "clearance": 0.003,
            "entrance": -0.1, "tilt_deg": tilt}


def test_peg_summary_takes_the_deepest_step_inside_the_radius():
    trace = [_peg(-0.3, 0.1), _peg(-0.1, 0.002, tilt=4.0), _peg(-0.02, 0.05), _peg(-0.12, 0.001)]
    out = phases.peg_summary(trace)
    # -0.02 is deeper but 50 mm off the axis, outside the 20 mm radius
    assert out["deepest_in_radius_mm"] == pytest.approx(-100.0)
    assert out["lateral_there_mm"] == pytest.approx(2.0)
    assert out["tilt_there_deg"] == 4.0
    assert out["closest_lateral_mm"] == pytest.approx(1.0)
    assert (out["clearance_mm"], out["entrance_mm"]) == (pytest.approx(3.0), pytest.approx(-100.0))
    assert phases.peg_summary([_peg(-0.3, 0.1)])["deepest_in_radius_mm"] is None


def test_plug_and_pick_summaries():
    plug = [{"dist": 0.2, "angle": 1.0, "axial": -0.2, "off_axis": 0.0},
            {"dist": 0.017, "angle": 0.05, "axial": -0.016, "off_axis": 0.006}]
    out = phases.plug_summary(plug)
    assert out["closest_to_goal_mm"] == pytest.approx(17.0)
    assert (out["angle_at_closest"], out["axial_at_closest_mm"]) == (0.05, pytest.approx(-16.0))
    pick = [{"grasped": False, "z": 0.02, "to_goal": 0.3}, {"grasped": True, "z": 0.12, "to_goal": 0.04},
            {"grasped": True, "z": 0.08, "to_goal": 0.03}]
    out = phases.pick_summary(pick)
    assert out["lift_mm"] == pytest.approx(100.0)
    assert out["closest_to_goal_mm"] == pytest.approx(30.0)
