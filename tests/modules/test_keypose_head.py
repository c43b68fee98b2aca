import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from topic_rl.continual.trainer import BCConfig, BCTrainer, fit_normalization, make_bc_loss
from topic_rl.data.buffers import ActionTargets, SessionReplayBuffers, session_demos
from topic_rl.modules.keypose_head import KeyPoseHead, frame_layout, is_frame_entry
from topic_rl.modules.policy import make_policy
from topic_rl.modules.text import FrozenTextEncoder
from topic_rl.objectives.keypose import KeyPoseLoss


@pytest.fixture(scope="module")
def encoder():
    return FrozenTextEncoder()


def _obs(batch=2):
    q = torch.tensor([0.0, 1.0, 0.0, 0.0])
    return TensorDict({
        "agent": {"qpos": torch.randn(batch, 9)},
        "extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0.0, 0.3]), q]).expand(batch, 7).clone(),
                  "obj_pose": torch.tensor([0.05, 0.02, 0.02, 1.0, 0, 0, 0]).expand(batch, 7).clone(),
                  "goal_pos": torch.tensor([0.1, -0.1, 0.2]).expand(batch, 3).clone(),
                  "tcp_to_obj_pos": torch.randn(batch, 3)}}, [batch])


def test_frames_are_the_pose_valued_entries():
    layout = frame_layout(_obs(), max_entry_dim=32)
    assert layout.keys == [("extra", "goal_pos"), ("extra", "obj_pose"), ("extra", "tcp_pose")]
    assert layout.full_pose == [False, True, True]
    # tokens in sorted key order: agent/qpos, extra/goal_pos, obj_pose, tcp_pose, tcp_to_obj_pos
    assert layout.token_index == [1, 2, 3] and layout.num_tokens == 5
    assert not is_frame_entry(("extra", "tcp_to_obj_pos"), 3)


def _keypose_policy(suite, encoder, obs):
    torch.manual_seed(0)
    entries = [("agent", "qpos"), ("extra", "tcp_pose"), ("extra", "obj_pose"), ("extra", "goal_pos"),
               ("extra", "tcp_to_obj_pos")]
    policy = make_policy(suite.instructions, encoder, entries,
                         action_dim=7, horizon=1, width=32, depth=1, action="keypose")
    return policy


def test_prediction_translates_with_the_chosen_frame(tiny_suite, encoder):
    """With the head's decisions held fixed (its trunk cut off from the features), moving the
    object and the goal moves the predicted key pose by exactly as much."""
    obs = _obs()
    policy = _keypose_policy(tiny_suite, encoder, obs)
    head = policy.module[-1].module
    assert isinstance(head, KeyPoseHead)
    with torch.no_grad():
        head.trunk[1].weight.zero_()  # decisions no longer depend on the observation's values
        td = TensorDict({"observation": obs, "instruction": torch.zeros(2, dtype=torch.long)}, [2])
        front = TensorDictSequential(*list(policy.module)[:-1])
        names = front(td.clone(False))["obs_tokens", "names"]
        # point the frame query at the object's aligned frame, the anchor query at the tcp
        layout = frame_layout(obs, 32)
        obj_token = names[0, layout.token_index[layout.keys.index(("extra", "obj_pose"))]]
        head.frame_query.weight.zero_()
        head.frame_query.bias.copy_(50 * (head.frame_key(obj_token) + head.aligned_key))
        head.anchor_query.weight.zero_()
        head.anchor_query.bias.copy_(50 * head.tcp_anchor_key)
        before = policy(td.clone(False))["action_chunk"]
        shift = torch.tensor([0.07, -0.03, 0.01])
        moved = obs.clone()
        moved["extra", "obj_pose"][:, :3] += shift
        moved["extra", "goal_pos"] += shift
        after = policy(td.clone(False).set("observation", moved))["action_chunk"]
    assert torch.allclose(after[..., :3] - before[..., :3], shift.expand(2, 1, 3), atol=1e-5)
    assert torch.allclose(after[..., 3:], before[..., 3:], atol=1e-5)


def test_one_demo_trained_prediction_follows_the_object(tiny_suite, demo_cache, encoder):
    """Trained on one PickCube demo (translation-augmented), the first key pose (above the
    cube) follows the cube to a place the demo never had it."""
    demos = session_demos(tiny_suite, 1, 1, root=demo_cache)
    buffers = SessionReplayBuffers(ActionTargets("keypose", 1), action_dim=7, seed=0)
    part = buffers.add_session(0, demos, {"PickCube": tiny_suite.task("PickCube").instruction_id})
    torch.manual_seed(0)
    policy = make_policy(tiny_suite.instructions, encoder, [], action_dim=7, horizon=1, width=32, depth=1,
                         action="keypose", obs_noise=0.1)
    fit_normalization(policy, part, encoder, actions=True)
    BCTrainer(policy, BCConfig(steps=150, batch_size=64, lr=1e-3, warmup_steps=10, progress=False)).fit(part)
    first = part.task_buffer("PickCube")[:][:1]
    policy.eval()
    with torch.no_grad():
        before = policy(first.clone())["action_chunk"][0, 0]
        moved = first.clone()
        shift = torch.tensor([-0.06, 0.05, 0.0])
        moved["observation", "extra", "obj_pose"][..., :3] += shift
        moved["observation", "extra", "tcp_to_obj_pos"] += shift
        after = policy(moved)["action_chunk"][0, 0]
    target = first["action_chunk"][0, 0]
    assert (before[:3] - target[:3]).norm() < 0.01  # it fits its demo
    assert (after[:3] - before[:3] - shift).norm() < 0.01  # and moves with the cube


def test_keypose_policy_uses_its_own_loss(tiny_suite, encoder):
    policy = _keypose_policy(tiny_suite, encoder, _obs())
    loss = make_bc_loss(policy)
    assert isinstance(loss, KeyPoseLoss)
    td = TensorDict({"observation": _obs(), "instruction": torch.zeros(2, dtype=torch.long),
                     "action_chunk": torch.cat([_obs()["extra", "tcp_pose"], torch.ones(2, 1)], -1)[:, None],
                     "action_is_pad": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    out = loss(td)
    out["loss_bc"].backward()
    assert {"loss_pose", "loss_near", "loss_anchor", "loss_gripper"} <= set(out.keys())
    assert policy.module[-1].module.proto_pos.grad is not None


def test_camera_observations_are_refused_for_key_poses(tiny_suite, encoder):
    with pytest.raises(NotImplementedError, match="state entries"):
        make_policy(tiny_suite.instructions, encoder, [], action_dim=7, cameras=["base_camera"],
                    image_size=(64, 64), action="keypose")
