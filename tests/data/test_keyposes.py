import pytest
import torch
from tensordict import TensorDict

from topic_rl.data.buffers import ActionTargets, SessionReplayBuffers, session_demos
from topic_rl.data.keyposes import (
    KeyframeConfig,
    KeyframeError,
    add_keypose_targets,
    episode_keyframes,
    path_error_keyframes,
    peract_keyframes,
)
from topic_rl.data.store import episode_bounds


def _still(tcp_path, stops=(), moving=0.5):
    """qvel of a synthetic arm: moving everywhere but at ``stops``."""
    qvel = torch.full((len(tcp_path) - 1, 9), moving)
    for i in stops:
        qvel[i] = 0.0
    return qvel


def _path(points, steps_per_segment=10):
    out = [torch.tensor(points[0], dtype=torch.float32)]
    for a, b in zip(points[:-1], points[1:]):
        a, b = torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)
        out += [a + (b - a) * (k / steps_per_segment) for k in range(1, steps_per_segment + 1)]
    pos = torch.stack(out)
    quat = torch.tensor([0.0, 1.0, 0.0, 0.0]).expand(len(pos), 4)
    return torch.cat([pos, quat], -1)


def test_peract_rule_finds_gripper_changes_stops_and_the_end():
    tcp = _path([(0, 0, 0.2), (0.1, 0, 0.2), (0.1, 0.1, 0.1), (0.0, 0.1, 0.1)])  # 31 observations
    gripper = torch.ones(30)
    gripper[20:] = -1.0  # closes at step 20
    # a stop at the corner (step 10), one at the very start (still arm: dropped, no motion yet)
    # and one just before the gripper change (a deceleration into it: dropped)
    qvel = _still(tcp, stops=(1, 10, 18))
    assert peract_keyframes(tcp, qvel, gripper) == [10, 20, 30]


def test_peract_rule_keeps_an_initial_gripper_close():
    tcp = _path([(0, 0, 0.2), (0.1, 0, 0.2)])
    gripper = -torch.ones(10)  # closed from the first step, as PushCube's demos are
    assert peract_keyframes(tcp, _still(tcp), gripper) == [0, 10]


def test_path_error_rule_keeps_the_corners_of_a_drawn_triangle():
    tcp = _path([(0, 0, 0.1), (0.1, 0, 0.1), (0.05, 0.08, 0.1), (0, 0, 0.1)])  # 31 observations
    gripper = -torch.ones(30)
    frames = path_error_keyframes(tcp, gripper, KeyframeConfig(rule="path_error", epsilon=0.002))
    assert frames == [0, 10, 20, 30]
    # a looser tolerance cuts a corner
    assert len(path_error_keyframes(tcp, gripper, KeyframeConfig(rule="path_error", epsilon=0.05))) < 4


def test_keyframes_of_real_push_demos_match_hand_checked_indices(tiny_suite, demo_cache):
    demos = session_demos(tiny_suite, 0, 1, root=demo_cache)["PushCube"]
    starts, lengths = episode_bounds(demos)
    found = [episode_keyframes(demos[int(s): int(s + n)]) for s, n in zip(starts, lengths)]
    # checked by hand against the demos' qvel, tcp path and gripper command: the gripper
    # closes at step 0, the arm stops behind the cube, then pushes it to the goal (the end)
    assert found == [[0, 38, int(lengths[0])], [0, 35, int(lengths[1])]]
    ep = demos[: int(lengths[0])]
    assert (ep["action"][:, -1] == -1).all()
    assert ep["observation", "agent", "qvel"][38, :7].abs().max() < 0.1


def test_keypose_targets_point_each_step_at_its_next_keyframe(tiny_suite, demo_cache):
    demos = session_demos(tiny_suite, 0, 1, root=demo_cache)["PushCube"]
    td = TensorDict({k: demos.get(k) for k in demos.keys()}, demos.batch_size)
    td = add_keypose_targets(td, horizon=2)
    n0 = int(episode_bounds(td)[1][0])
    chunk, pad = td["action_chunk"], td["action_is_pad"]
    assert chunk.shape == (len(td), 2, 8) and pad.shape == (len(td), 2)
    tcp = td["observation", "extra", "tcp_pose"]
    # step 0 targets itself (close the gripper where you are), steps 1..37 the stop at 38
    # (then the end); the last steps only the end (padded)
    assert torch.allclose(chunk[0, 0, :7], tcp[0]) and torch.allclose(chunk[0, 1, :7], tcp[38])
    assert torch.allclose(chunk[1, 0, :7], tcp[38]) and torch.allclose(chunk[37, 0, :7], tcp[38])
    assert torch.allclose(chunk[38, 0, :7], td["next", "observation", "extra", "tcp_pose"][n0 - 1])
    assert not pad[0].any() and pad[n0 - 1, 1] and not pad[n0 - 1, 0]
    # only the observations a policy is queried from: the start and each arrival (+ 6 steps)
    kept = add_keypose_targets(TensorDict({k: demos.get(k) for k in demos.keys()}, demos.batch_size),
                               samples="arrivals")
    first_episode = kept["step"][kept["episode"] == 0].tolist()
    assert first_episode == list(range(7)) + list(range(38, 45))
    assert (chunk[:n0, :, 7] == -1).all()


def test_session_buffers_sample_keypose_targets(tiny_suite, demo_cache):
    buffers = SessionReplayBuffers(ActionTargets("keypose", 3), action_dim=7, seed=0)
    buffers.add_session(0, session_demos(tiny_suite, 0, 1, root=demo_cache), {"PushCube": 0, "PullCube": 4})
    batch = buffers.sample(0, 8)
    assert batch["action_chunk"].shape == (2, 4, 3, 8)
    assert batch["action_is_pad"].shape == (2, 4, 3)


def test_keyframes_need_state_dict_observations():
    td = TensorDict({"observation": torch.zeros(5, 3), "action": torch.zeros(5, 7),
                     "next": {"observation": torch.zeros(5, 3)}}, [5])
    with pytest.raises(KeyframeError, match="state_dict"):
        episode_keyframes(td)


def test_bad_keyframe_rule_is_refused():
    with pytest.raises(ValueError, match="keyframes rule"):
        KeyframeConfig(rule="awe")


def _stick_episode(rotation_actions: bool) -> TensorDict:
    """A drawing stroke by a gripperless arm (``panda_stick``: 6-number actions) that stops at
    the triangle's corners (steps 10 and 20)."""
    tcp = _path([(0, 0, 0.1), (0.1, 0, 0.1), (0.05, 0.08, 0.1), (0, 0, 0.1)])  # 31 observations
    action = torch.zeros(30, 6)
    if rotation_actions:
        action[:, 5] = torch.linspace(-0.05, 0.05, 30)  # the last number is a yaw rate, not a gripper
    qvel = _still(tcp, stops=(10, 20))
    return TensorDict({
        "observation": {"extra": {"tcp_pose": tcp[:-1]}, "agent": {"qvel": qvel}},
        "next": {"observation": {"extra": {"tcp_pose": tcp[1:]}, "agent": {"qvel": qvel}}},
        "action": action, "episode": torch.zeros(30, dtype=torch.long),
    }, [30])


@pytest.mark.parametrize("rotation_actions", [False, True])
def test_a_robot_without_a_gripper_has_no_gripper_key_frames(rotation_actions):
    # read as a gripper command, panda_stick's yaw rate changed every step: 100 key frames per
    # DrawTriangle demo instead of its corners; a padded zero made a "close" at step 0
    ep = _stick_episode(rotation_actions)
    assert episode_keyframes(ep) == [10, 20, 30]
    td = ActionTargets("keypose").add(ep.clone(), action_dim=7)
    assert td["action"].shape[-1] == 7  # padded to the suite's width after the key frames
    assert torch.equal(td["keyframe"].unique(), torch.tensor([10, 20, 30]))
    assert (td["action_chunk"][..., 7] == 1.0).all()  # the gripper command stays open
