import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from topic_rl.envs.keypose_env import ExecutorConfig, KeyPoseEnv
from topic_rl.envs.maniskill import ManiSkillEnv
from topic_rl.poses import pose_distance


def _env(max_episode_steps=100):
    return KeyPoseEnv(ManiSkillEnv("PickCube-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose",
                                   max_episode_steps=max_episode_steps))


def test_executor_reaches_a_key_pose_and_counts_its_control_steps():
    env = _env()
    try:
        check_env_specs(env)
        td = env.reset(TensorDict({"episode_seed": torch.tensor(3)}, []))
        start = env.tcp_pose()
        target = start.clone()
        target[:3] += torch.tensor([0.06, -0.04, 0.03])
        td["action"] = torch.cat([target, torch.tensor([-1.0])])  # and close the gripper there
        out = env.step(td)["next"]
        dist, angle = pose_distance(env.tcp_pose(), target)
        assert dist < 0.006 and angle < 0.05
        # 8 cm at 1 cm per step, at most 8 settling steps, 6 gripper steps
        steps = int(out["inner_steps"])
        assert 8 + 6 <= steps <= 8 + 8 + 6
        assert torch.allclose(out["observation", "extra", "tcp_pose"], env.tcp_pose(), atol=1e-5)
        assert not bool(out["done"])
    finally:
        env.close()


@pytest.mark.parametrize("motion", ["straight", "screw"])
def test_inner_steps_count_toward_the_episode_limit(motion):
    env = _env(max_episode_steps=10) if motion == "straight" else _screw_env(max_episode_steps=10)
    try:
        td = env.reset(TensorDict({"episode_seed": torch.tensor(0)}, []))
        target = env.tcp_pose().clone()
        target[:3] += torch.tensor([0.3, 0.0, 0.0])  # 30 control steps away by straight lines
        td["action"] = torch.cat([target, torch.tensor([1.0])])
        out = env.step(td)["next"]
        assert int(out["inner_steps"]) == 10
        assert bool(out["truncated"]) and bool(out["done"])
    finally:
        env.close()


def test_keypose_env_refuses_another_controller():
    env = ManiSkillEnv("PickCube-v1", obs_mode="state_dict", control_mode="pd_joint_pos")
    try:
        with pytest.raises(ValueError, match="pd_ee_delta_pose"):
            KeyPoseEnv(env)
    finally:
        env.close()


def test_executor_config_is_checked():
    with pytest.raises(ValueError, match="max_step_m"):
        ExecutorConfig(max_step_m=0)


def test_executor_follows_a_scene_rebuilt_on_reset():
    """PegInsertionSide rebuilds its scene (a new agent and controllers) on every reset."""
    env = KeyPoseEnv(ManiSkillEnv("PegInsertionSide-v1", obs_mode="state_dict",
                                  control_mode="pd_ee_delta_pose"))
    try:
        for seed in (0, 1):
            td = env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, []))
            target = env.tcp_pose().clone()
            target[:3] += torch.tensor([0.0, 0.05, 0.03])
            td["action"] = torch.cat([target, torch.tensor([1.0])])
            out = env.step(td)["next"]
            assert pose_distance(out["observation", "extra", "tcp_pose"], target)[0] < 0.006
    finally:
        env.close()


def _grasp_cube(env, seed: int) -> TensorDict:
    """Down onto PickCube's cube, close the fingers, lift it 5 cm: the cube is then held."""
    td = env.reset(TensorDict({"episode_seed": torch.tensor(seed)}, []))
    above = env.tcp_pose().clone()
    cube = td["observation", "extra", "obj_pose"][:3]
    for height, gripper in ((0.06, 1.0), (0.0, 1.0), (0.0, -1.0), (0.05, -1.0)):
        target = above.clone()
        target[:3] = cube + torch.tensor([0.0, 0.0, height])
        td["action"] = torch.cat([target, torch.tensor([gripper])])
        td = env.step(td)["next"]
    return td


def test_refine_held_puts_the_held_object_where_the_key_pose_puts_it():
    """With ``refine_held`` the executor corrects by the held cube's error after arrival: the
    cube ends closer to ``target * (tcp^-1 * cube)`` (its in-hand transform when the key pose
    was sent) than with the tcp's own tolerance."""
    from topic_rl.poses import pose_inv, pose_mul

    errors = {}
    for refine in (0, 4):
        env = KeyPoseEnv(ManiSkillEnv("PickCube-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose",
                                      max_episode_steps=200), ExecutorConfig(refine_held=refine))
        try:
            assert env._held_object(env.reset(TensorDict({"episode_seed": torch.tensor(1)}, []))["observation"]) is None
            td = _grasp_cube(env, seed=1)
            assert env._held_object(td["observation"])[0] == "obj_pose"
            tcp, cube = env.tcp_pose(), td["observation", "extra", "obj_pose"]
            away = cube[:2] - td["observation", "extra", "goal_pos"][:2]  # PickCube ends at its goal
            target = tcp.clone()
            target[:2] += 0.08 * away / away.norm()
            target[2] += 0.03
            goal = pose_mul(target, pose_mul(pose_inv(tcp), cube))
            td["action"] = torch.cat([target, torch.tensor([-1.0])])
            out = env.step(td)["next"]
            assert not bool(out["done"])
            errors[refine] = pose_distance(out["observation", "extra", "obj_pose"], goal)
        finally:
            env.close()
    dist, angle = errors[4]
    assert dist < 0.0015 and angle < 0.015, errors
    assert dist < errors[0][0], errors


def _screw_env(max_episode_steps=100):
    return KeyPoseEnv(ManiSkillEnv("PickCube-v1", obs_mode="state_dict", control_mode="pd_joint_pos",
                                   max_episode_steps=max_episode_steps), ExecutorConfig(motion="screw"))


def test_screw_motion_reaches_a_key_pose_and_counts_its_control_steps():
    env = _screw_env()
    try:
        check_env_specs(env)
        td = env.reset(TensorDict({"episode_seed": torch.tensor(3)}, []))
        target = env.tcp_pose().clone()
        target[:3] += torch.tensor([0.06, -0.04, 0.03])
        td["action"] = torch.cat([target, torch.tensor([-1.0])])
        out = env.step(td)["next"]
        dist, angle = pose_distance(env.tcp_pose(), target)
        assert dist < 0.004 and angle < 0.05
        steps = int(out["inner_steps"])
        assert 6 < steps < 100  # a planned motion, then the 6 gripper steps
        fingers = out["observation", "agent", "qpos"][-2:]
        assert float(fingers.sum()) < 0.02  # closed on nothing
        # a key pose the arm is already on still takes a control step
        td = out.clone()
        td["action"] = torch.cat([env.tcp_pose(), torch.tensor([-1.0])])
        assert int(env.step(td)["next", "inner_steps"]) >= 1
    finally:
        env.close()


def test_screw_motion_that_mplib_cannot_time_holds_the_arm():
    """mplib raises where TOPP cannot time a screw path (met replaying StackPyramid): the key
    pose is then one that finds no plan, and the arm holds through the settle steps."""
    env = _screw_env()
    try:
        td = env.reset(TensorDict({"episode_seed": torch.tensor(3)}, []))
        start = env.tcp_pose().clone()
        planner = env._screw_planner().planner
        calls = []

        def fail(*args, **kwargs):
            calls.append(1)
            raise RuntimeError("Fail to parameterize path")

        planner.plan_screw = fail
        target = start.clone()
        target[:3] += torch.tensor([0.06, 0.0, 0.0])
        td["action"] = torch.cat([target, torch.tensor([1.0])])
        out = env.step(td)["next"]
        assert len(calls) == 2  # tried twice, as ManiSkill's solvers do
        assert int(out["inner_steps"]) >= 1 + env.cfg.settle_steps
        assert pose_distance(env.tcp_pose(), start)[0] < 0.01  # held where it was
    finally:
        env.close()


def test_make_env_picks_the_controller_of_a_tasks_executor_motion():
    """fsail15's PlugCharger is reached by screw motions (its suite entry): make_env builds it
    on pd_joint_pos, and the other tasks on the suite's pd_ee_delta_pose."""
    from topic_rl.envs import load_suite
    from topic_rl.envs.factory import make_env

    suite = load_suite("envs/fsail15.yaml")
    for name, motion, mode in (("PlugCharger", "screw", "pd_joint_pos"), ("PickCube", "straight", "pd_ee_delta_pose")):
        env = make_env(suite.task(name), suite, executor=ExecutorConfig())
        try:
            assert (env.cfg.motion, env.env.control_mode) == (motion, mode)
        finally:
            env.close()
    dense = make_env(suite.task("PlugCharger"), suite)  # no executor: the dense policies' controller
    try:
        assert dense.control_mode == "pd_ee_delta_pose"
    finally:
        dense.close()


def test_executor_motion_and_aim_are_checked():
    with pytest.raises(ValueError, match="executor.motion"):
        ExecutorConfig(motion="teleport")
    with pytest.raises(ValueError, match="refine_aim"):
        ExecutorConfig(refine_aim="object")
