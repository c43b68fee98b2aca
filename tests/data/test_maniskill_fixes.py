"""The two corrections to ManiSkill's replay tool, shown on real recordings."""

import contextlib
import io

import h5py
import pytest

import topic_rl.data.generate as gen
from topic_rl.data.h5 import read_maniskill_trajectories


def _plan(tiny_suite, env_id_task, seeds, out_dir):
    plan_h5, n, _ = gen._plan_chunk(tiny_suite.task(env_id_task), seeds, out_dir)
    assert n == len(seeds)
    return plan_h5


def _replay(plan_h5, control_mode, fixed: bool):
    from mani_skill.trajectory import replay_trajectory as rt

    from topic_rl.data.maniskill_fixes import patched_replay

    args = rt.Args(traj_path=str(plan_h5), obs_mode="state", target_control_mode=control_mode,
                   save_traj=True, sim_backend="physx_cpu", num_envs=1)
    with contextlib.redirect_stdout(io.StringIO()), (patched_replay() if fixed else contextlib.nullcontext()):
        rt.main(args)
    return plan_h5.with_name(f"plan.state.{control_mode or 'pd_joint_pos'}.physx_cpu.h5")


@pytest.mark.parametrize("fixed", [False, True])
def test_failed_replay_does_not_leak_into_next_demo(tmp_path, tiny_suite, fixed):
    plan_h5 = _plan(tiny_suite, "PushCube", range(2), tmp_path)
    with h5py.File(plan_h5, "r+") as f:  # make the first demo fail: the arm never moves
        f["traj_0/actions"][...] = f["traj_0/actions"][0]
    out = _replay(plan_h5, None, fixed)
    episodes = read_maniskill_trajectories(out)
    assert [ep["episode_seed"] for ep, _ in episodes] == [1]
    with h5py.File(plan_h5, "r") as f:
        planned = f["traj_1/actions"].shape[0]
    if fixed:
        assert len(episodes[0][1]) == planned
        gen.verify_replay_starts(plan_h5, out)
    else:  # ManiSkill 3.0.1 as shipped: seed 0's steps are saved in front of seed 1's
        assert len(episodes[0][1]) > planned
        with pytest.raises(gen.DemoGenerationError, match="does not start from that seed"):
            gen.verify_replay_starts(plan_h5, out)


def test_base_frame_conversion_on_a_rotated_robot(tmp_path, tiny_suite):
    from dataclasses import replace

    task = replace(tiny_suite.task("PushCube"), name="RollBall", env_id="RollBall-v1",
                   max_episode_steps=300)
    plan_h5, n, _ = gen._plan_chunk(task, range(2), tmp_path)
    assert n == 2
    shipped = read_maniskill_trajectories(_replay(plan_h5, "pd_ee_delta_pose", fixed=False))
    fixed = read_maniskill_trajectories(_replay(plan_h5, "pd_ee_delta_pose", fixed=True))
    assert len(shipped) == 0  # RollBall's base is yawed -90 degrees: tracking diverges
    assert len(fixed) >= 1
