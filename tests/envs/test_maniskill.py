import pytest
import torch
from tensordict import LazyStackedTensorDict
from torchrl.envs.utils import check_env_specs

from topic_rl.envs import ManiSkillEnv, make_env


@pytest.mark.parametrize(
    "env_id, obs_mode, control_mode",
    [("PickCube-v1", "state", "pd_joint_pos"), ("PushCube-v1", "state_dict", "pd_ee_delta_pose"),
     ("StackCube-v1", "state_dict", "pd_joint_pos")],
)
def test_check_env_specs(env_id, obs_mode, control_mode):
    env = ManiSkillEnv(env_id, obs_mode=obs_mode, control_mode=control_mode, max_episode_steps=20)
    check_env_specs(env)
    td = env.rollout(5)
    assert td.batch_size == torch.Size([5])
    assert td["next", "success"].dtype == torch.bool
    assert td["instruction"].dtype == torch.int64
    if obs_mode == "state_dict":
        assert ("observation", "agent", "qpos") in td.keys(True)
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "state_dict"])
def test_lean_step_matches_torchrl_checked_step(obs_mode):
    """The lean step path (no done completion, the env's own step_mdp and step_and_maybe_reset)
    gives what TorchRL's checked, generic path gives: every entry, across resets, with an extra
    policy output carried to the next root, in both rollout loops."""

    def policy(td):  # random actions and an extra output, which step_mdp keeps in the root
        td.set("memory", td.get("memory", torch.zeros(())) + 1)
        return env.rand_action(td)

    def late(td):  # an output from the third step on: the steps' keys differ, tensordict stacks them
        if td["instruction"].dim() == 0 and late.calls == 2:
            td.set("late", torch.ones(()))
        late.calls += 1
        return env.rand_action(td)

    rollouts = []
    for checks in (False, True):
        env = ManiSkillEnv("PickCube-v1", obs_mode=obs_mode, control_mode="pd_ee_delta_pose",
                           max_episode_steps=6)
        env.run_type_checks = checks
        late.calls = 0
        assert (env._step_mdp == env._next_root) is not checks  # the lean path is the one taken
        env.set_seed(3)
        torch.manual_seed(0)
        rollouts.append(env.rollout(14, policy, break_when_any_done=False))  # two resets inside
        rollouts.append(env.rollout(9, policy, break_when_any_done=True))  # stops at the limit
        rollouts.append(env.rollout(4))  # random actions
        rollouts.append(env.rollout(5, late, break_when_any_done=False))  # steps with other keys
        env.close()
    n = len(rollouts) // 2
    for lean, checked in zip(rollouts[:n], rollouts[n:]):
        assert type(lean) is type(checked)
        assert set(lean.keys(True, True)) == set(checked.keys(True, True))
        for key in checked.keys(True, True):
            assert lean[key].shape == checked[key].shape and lean[key].dtype == checked[key].dtype, key
            assert torch.equal(lean[key], checked[key]), key
    assert rollouts[0]["next", "done"].sum() == 2 and rollouts[0]["next", "reward"].shape == (14, 1)
    assert rollouts[0]["memory"].tolist() == list(range(1, 15))  # carried step to step, reset too
    assert rollouts[1].batch_size == (6,)
    assert isinstance(rollouts[3], LazyStackedTensorDict)  # as TorchRL's maybe_dense_stack gives


def test_time_limit_truncates():
    env = ManiSkillEnv("PushCube-v1", obs_mode="state", control_mode="pd_joint_pos", max_episode_steps=7)
    td = env.rollout(20, break_when_any_done=True)
    assert td.batch_size[0] == 7
    assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()


def test_instruction_and_action_padding(tiny_suite):
    task = tiny_suite.task("PullCube")
    env = make_env(task, tiny_suite, instruction_id=task.paraphrase_ids[1])
    td = env.reset()
    assert td["instruction"].item() == task.paraphrase_ids[1]
    assert env.action_spec.shape == (7,) and env.native_action_dim == 7
    env.close()
    padded = ManiSkillEnv("PushCube-v1", control_mode="pd_ee_delta_pose", action_dim=9)
    assert padded.action_spec.shape == (9,)
    check_env_specs(padded)
    with pytest.raises(ValueError, match="raise action_dim"):
        ManiSkillEnv("PushCube-v1", control_mode="pd_ee_delta_pose", action_dim=3)


def test_episode_seed_reproduces_initial_state():
    env = ManiSkillEnv("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos")
    seed = torch.tensor(123)
    a = env.reset(env.reset().empty().set("episode_seed", seed))["observation"]
    env.rollout(3)
    b = env.reset(env.reset().empty().set("episode_seed", seed))["observation"]
    c = env.reset()["observation"]
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_cpu_refuses_num_envs():
    with pytest.raises(ValueError, match="needs GPU physics"):
        ManiSkillEnv("PickCube-v1", num_envs=4, sim_backend="cpu")


def test_unknown_task():
    with pytest.raises(ValueError, match="unknown ManiSkill task 'NoSuchTask-v1'"):
        ManiSkillEnv("NoSuchTask-v1")


def test_reset_seeds_are_used_in_order():
    ref = ManiSkillEnv("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos")
    first = [ref.reset(ref.reset().empty().set("episode_seed", torch.tensor(s)))["observation"]
             for s in (7, 8)]
    env = ManiSkillEnv("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos",
                       reset_seeds=[7, 8])
    assert torch.equal(env.reset()["observation"], first[0])
    assert torch.equal(env.reset()["observation"], first[1])
    with pytest.raises(RuntimeError, match="reset_seeds exhausted after 2"):
        env.reset()


@pytest.mark.slow  # two env processes (20 s): -m slow, for the default suite's time
def test_parallel_env_runs_on_two_processes(tiny_suite):
    from topic_rl.envs import make_parallel_env

    task = tiny_suite.task("PushCube")
    env = make_parallel_env(task, tiny_suite, num_workers=2, max_episode_steps=10)
    env.set_seed(0)  # each worker gets its own seed
    td = env.rollout(10)
    assert td.batch_size == torch.Size([2, 10])
    assert td["next", "truncated"][:, -1].all()
    obs = td["observation", "extra", "goal_pos"][:, 0]
    assert not torch.allclose(obs[0], obs[1])  # the two workers play different episodes
    env.close()
    # fixed evaluation seeds reach the workers through their constructors
    seeded = make_parallel_env(task, tiny_suite, num_workers=2, reset_seeds=[7, 7, 8, 9])
    goal = seeded.reset()["observation", "extra", "goal_pos"]
    assert torch.allclose(goal[0], goal[1])  # both workers reset with seed 7
    seeded.close()


def test_rgbd_has_every_camera():
    env = ManiSkillEnv("PegInsertionSide-v1", obs_mode="rgbd", control_mode="pd_ee_delta_pose",
                       max_episode_steps=5)
    check_env_specs(env)
    td = env.rollout(2)
    cams = set(td["observation", "sensor_data"].keys())
    assert cams == {"base_camera", "hand_camera"}  # panda_wristcam: a fixed and a wrist view
    rgb = td["observation", "sensor_data", "base_camera", "rgb"]
    assert rgb.dtype == torch.uint8 and rgb.shape[-1] == 3 and rgb.float().std() > 1
    env.close()
