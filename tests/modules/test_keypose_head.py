import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from topic_rl.continual.trainer import BCConfig, BCTrainer, fit_normalization, make_bc_loss
from topic_rl.data.buffers import ActionTargets, SessionReplayBuffers, session_demos
from topic_rl.modules.keypose_head import (
    MASKED_LOGP,
    OBJECT_AXES,
    TCP_AXES,
    KeyPoseHead,
    frame_layout,
    frame_marginal,
    held_objects,
    is_frame_entry,
    joint_logp,
    keypose_errors,
)
from topic_rl.modules.policy import make_policy
from topic_rl.modules.text import FrozenTextEncoder
from topic_rl.objectives.keypose import KeyPoseLoss
from topic_rl.poses import matrix_to_quat, pose_inv, pose_mul, rotation_6d_to_matrix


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


def test_held_anchors_allow_only_an_object_the_fingers_hold():
    tcp = torch.tensor([[0.0, 0.0, 0.1]]).expand(3, 3)
    objects = torch.tensor([[0.0, 0.0, 0.09], [0.5, 0.0, 0.02]]).expand(3, 2, 3)  # in the hand; far away
    qpos = torch.zeros(3, 9)
    qpos[0, -2:] = 0.02  # closed on a 4 cm cube
    qpos[1, -2:] = 0.0  # closed on nothing (PushCube's pusher)
    qpos[2, -2:] = 0.04  # open
    held = held_objects(objects, tcp, qpos)
    assert held.tolist() == [[True, False], [False, False], [False, False]]
    # a robot without fingers (panda_stick: 7 joints, the last two the arm's) holds nothing
    stick = torch.full((3, 7), 0.01)
    assert not held_objects(objects, tcp, stick).any()
    # in the head: the anchor pointer gives an object it cannot hold no probability
    head = KeyPoseHead(width=32, anchors="held")
    obs = _obs(batch=2)
    obs["agent", "qpos"][0, -2:] = 0.02  # holding: the object is 28 cm away though
    obs["extra", "obj_pose"][1, :3] = obs["extra", "tcp_pose"][1, :3]
    obs["agent", "qpos"][1, -2:] = 0.02  # holding the object at the tcp
    layout = frame_layout(obs, 32)
    dist = head.distribution(torch.randn(2, 3 + layout.num_tokens, 32), torch.ones(2, 3 + layout.num_tokens,
                                                                                    dtype=torch.bool), obs)
    p = dist["anchor_logp"].exp()[:, 0]  # [B, A]: the tcp, then obj_pose
    assert p[0, 1] == 0 and p[0, 0] == 1 and 0 < p[1, 1] < 1
    with pytest.raises(ValueError, match="anchors must be one of"):
        KeyPoseHead(width=32, anchors="any")


def test_a_goal_is_no_object_in_the_hand():
    """A goal pose at the tcp while the fingers hold something (a peg at its goal) is no
    anchor: only the object is, and with ``holding`` the tcp is then none either."""
    obs = _obs(batch=1)
    obs["extra", "goal_pose"] = obs["extra", "tcp_pose"].clone()  # the goal at the tcp
    obs["extra", "obj_pose"][0, :3] = obs["extra", "tcp_pose"][0, :3] + 0.01
    obs["agent", "qpos"][0, -2:] = 0.02  # closed on the object
    layout = frame_layout(obs, 32)
    feats, mask = torch.randn(1, 3 + layout.num_tokens, 32), torch.ones(1, 3 + layout.num_tokens, dtype=torch.bool)
    for anchors in ("held", "holding"):
        dist = KeyPoseHead(width=32, anchors=anchors).distribution(feats, mask, obs)
        assert dist["anchor_logp"].shape[-1] == 2  # the tcp and obj_pose: goal_pose is no anchor
    assert dist["anchor_logp"].exp()[0, 0].tolist() == pytest.approx([0.0, 1.0])


def test_seeded_templates_only_leave_unseeded_ones_no_probability():
    obs = _obs(batch=2)
    layout = frame_layout(obs, 32)
    features = torch.randn(2, 3 + layout.num_tokens, 32)
    mask = torch.ones(2, 3 + layout.num_tokens, dtype=torch.bool)
    for templates in ("seeded", "all"):
        head = KeyPoseHead(width=32, prototypes=8, templates=templates)
        p = head.distribution(features, mask, obs)["offset_logp"].exp()
        assert (p > 0).all()  # nothing seeded yet: every prototype is a candidate
        head.template_used[:3] = True
        p = head.distribution(features, mask, obs)["offset_logp"].exp()[..., 3:]
        assert (p == 0).all() if templates == "seeded" else (p > 0).all()
    with pytest.raises(ValueError, match="templates must be one of"):
        KeyPoseHead(width=32, templates="some")


def _keypose_policy(suite, encoder, obs, **kwargs):
    torch.manual_seed(0)
    entries = [("agent", "qpos"), ("extra", "tcp_pose"), ("extra", "obj_pose"), ("extra", "goal_pos"),
               ("extra", "tcp_to_obj_pos")]
    policy = make_policy(suite.instructions, encoder, entries,
                         action_dim=7, horizon=1, width=32, depth=1, action="keypose", **kwargs)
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


@pytest.mark.parametrize("positions", ["world", "tcp"])
def test_one_demo_trained_prediction_follows_the_object(tiny_suite, demo_cache, encoder, positions):
    """Trained on one PickCube demo (translation-augmented), the first key pose (above the
    cube) follows the cube to a place the demo never had it; the chosen templates also fit
    every key pose's gripper command."""
    demos = session_demos(tiny_suite, 1, 1, root=demo_cache)
    buffers = SessionReplayBuffers(ActionTargets("keypose", 1), action_dim=7, seed=0)
    part = buffers.add_session(0, demos, {"PickCube": tiny_suite.task("PickCube").instruction_id})
    torch.manual_seed(0)
    policy = make_policy(tiny_suite.instructions, encoder, [], action_dim=7, horizon=1, width=32, depth=1,
                         action="keypose", obs_noise=0.1, positions=positions)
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
    with torch.no_grad():
        every = part.task_buffer("PickCube")[:]
        pred = policy(every.clone())["action_chunk"][:, 0]
    assert (pred[:, 7] == every["action_chunk"][:, 0, 7]).float().mean() > 0.9  # every query observation


def test_fit_targets_seeds_templates_at_uncovered_key_poses(tiny_suite, demo_cache, encoder):
    """Templates start at demo key poses (offset from the nearest object
    or goal position, rotation, gripper) until each key pose has one within tolerance, using at
    most half the free ones; a later session's new key poses get free templates, and the
    seeded ones stay as they are."""
    demos = session_demos(tiny_suite, 1, 1, root=demo_cache)
    buffers = SessionReplayBuffers(ActionTargets("keypose", 1), action_dim=7, seed=0)
    part = buffers.add_session(0, demos, {"PickCube": tiny_suite.task("PickCube").instruction_id})
    head = KeyPoseHead(width=32, prototypes=16)
    data = part.task_buffer("PickCube")[:]
    head.fit_targets([data])
    seeded = head.template_used.nonzero().flatten()
    assert 0 < len(seeded) <= 8
    layout = frame_layout(data["observation"], 32)
    objects = [k for k in layout.keys if k != ("extra", "tcp_pose")]
    target = data["action_chunk"][:, 0]
    offsets = torch.stack([target[:, :3] - data["observation"].get(k)[:, :3] for k in objects], 1)
    nearest = offsets[torch.arange(len(offsets)), offsets.norm(dim=-1).argmin(-1)]  # [N, 3]
    poses = torch.cat([nearest, target[:, 3:7]], -1)
    templates = torch.cat([head.proto_pos, matrix_to_quat(rotation_6d_to_matrix(head.proto_rot))], -1)
    err = keypose_errors(templates[seeded][None], poses[:, None])  # [N, S]
    assert err.min(-1).values.max() <= 1.0  # every key pose covered
    match = err.argmin(0)  # each template is one of the key poses, with its gripper
    assert err[match, torch.arange(len(seeded))].max() < 1e-3
    assert torch.equal(head.proto_gripper[seeded] > 0, target[match, 7] > 0)
    # the same key poses again: nothing new; key poses 10 cm higher: free templates only
    before = head.proto_pos.detach().clone()
    assert head._seed_templates([data]) == []
    higher = data.clone()
    higher["action_chunk"][..., 2] += 0.1
    new = head._seed_templates([higher])
    assert new and not set(new) & set(seeded.tolist())
    assert torch.equal(head.proto_pos[seeded], before[seeded])


def test_min_move_passes_over_a_candidate_that_would_not_move():
    """A candidate at the current tcp pose is passed over for the next most likely one."""
    tcp = torch.tensor([[0.1, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]])
    other = torch.tensor([[0.1, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0]])
    dist = {"candidates": torch.stack([tcp, other], 1).reshape(1, 1, 1, 2, 1, 7),  # [B, K, A, F1, P, 7]
            "frame_logp": torch.log(torch.tensor([[[[0.9], [0.1]]]])), "anchor_logp": torch.zeros(1, 1, 1),
            "offset_logp": torch.zeros(1, 1, 1), "tcp": tcp, "gripper_logit": torch.ones(1)}  # one template
    assert torch.allclose(KeyPoseHead(32, min_move=None).predict(dist)[0, 0, :7], tcp[0])
    moved = KeyPoseHead(32, min_move=(0.005, 0.05)).predict(dist)
    assert torch.allclose(moved[0, 0, :7], other[0]) and moved[0, 0, 7] == 1.0


@pytest.mark.parametrize("toward", [False, True])
def test_keypose_policy_uses_its_own_loss(tiny_suite, encoder, toward):
    policy = _keypose_policy(tiny_suite, encoder, _obs(), keypose_toward_frames=toward)
    loss = make_bc_loss(policy)
    assert isinstance(loss, KeyPoseLoss)
    td = TensorDict({"observation": _obs(), "instruction": torch.zeros(2, dtype=torch.long),
                     "action_chunk": torch.cat([_obs()["extra", "tcp_pose"], torch.ones(2, 1)], -1)[:, None],
                     "action_is_pad": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    out = loss(td)
    out["loss_bc"].backward()
    assert {"loss_pose", "loss_near", "loss_anchor", "loss_gripper"} <= set(out.keys())
    assert policy.module[-1].module.proto_pos.grad is not None
    heavy = BCTrainer(policy, BCConfig(gripper_weight=4.0, progress=False)).loss  # a recipe's train.gripper_weight
    assert heavy.gripper_weight == 4.0 and loss.gripper_weight == 1.0
    assert torch.isclose(heavy(td)["loss_gripper"], 4 * out["loss_gripper"])


def test_camera_observations_are_refused_for_key_poses(tiny_suite, encoder):
    with pytest.raises(NotImplementedError, match="state entries"):
        make_policy(tiny_suite.instructions, encoder, [], action_dim=7, cameras=["base_camera"],
                    image_size=(64, 64), action="keypose")


def _decisions(policy, td):
    """The head's pooled features (what every choice is made from) and its distribution."""
    head = policy.module[-1].module
    out = TensorDictSequential(*list(policy.module)[:-1])(td.clone(False))
    h = head.trunk(head.pooled(out["features", "x"], out["features", "mask"]))
    return h, head.distribution(out["features", "x"], out["features", "mask"], td["observation"],
                                out["obs_tokens", "names"])


def test_scene_seen_from_the_gripper_translates_the_prediction_exactly(tiny_suite, encoder):
    """With ``positions="tcp"`` the head's decisions cannot follow where on the table the
    scene is: move the tcp, the object and the goal together (an untrained policy, nothing
    held fixed) and every choice stays, every observed-frame candidate moves by as much."""
    entries = [("agent", "qpos"), ("extra", "tcp_pose"), ("extra", "obj_pose"), ("extra", "goal_pos"),
               ("extra", "tcp_to_obj_pos")]
    obs = _obs()
    td = TensorDict({"observation": obs, "instruction": torch.zeros(2, dtype=torch.long)}, [2])
    shift = torch.tensor([0.07, -0.03, 0.0])
    moved = obs.clone()
    for key in ("tcp_pose", "obj_pose"):
        moved["extra", key][:, :3] += shift
    moved["extra", "goal_pos"] += shift
    moved["agent", "qpos"][:, :7] += 0.3  # the arm's joints say where the tcp is: not read
    moved_td = td.clone(False).set("observation", moved)
    decisions = {}
    for positions in ("tcp", "world"):
        torch.manual_seed(0)
        policy = make_policy(tiny_suite.instructions, encoder, entries, action_dim=7, horizon=1,
                             width=32, depth=1, action="keypose", positions=positions).eval()
        with torch.no_grad():
            decisions[positions] = _decisions(policy, td), _decisions(policy, moved_td)
    (h, dist), (h_moved, dist_moved) = decisions["tcp"]
    assert torch.allclose(h, h_moved, atol=1e-5)
    for key in ("frame_logp", "anchor_logp", "gripper_logit"):
        assert torch.allclose(dist[key], dist_moved[key], atol=1e-5)
    observed = dist["candidates"][..., 1:, :, :]  # [B, K, A, F, P, 7]: frame 0 is the world
    moved_obs = dist_moved["candidates"][..., 1:, :, :]
    assert observed.shape[-3:-1] == (5, 64)  # goal, obj, tcp, and obj, tcp with the world's axes; 64 templates
    assert torch.allclose(moved_obs[..., :3] - observed[..., :3], shift, atol=1e-5)
    assert torch.allclose(moved_obs[..., 3:], observed[..., 3:], atol=1e-5)
    # seen in world positions, the same policy's decisions follow the positions
    (h, _), (h_moved, _) = decisions["world"]
    assert not torch.allclose(h, h_moved, atol=1e-4)


def test_the_frame_choice_is_conditioned_on_the_template():
    """Two phases asked from the same features (PokeCube's: one template is the cube's, the
    other the tcp's): each template learns its own frame, which one frame choice shared by
    every template cannot; a head saved without the templates' frame queries loads with
    them at zero and chooses as it did."""
    obs = _obs(batch=2)
    layout = frame_layout(obs, 32)
    features = torch.randn(1, 3 + layout.num_tokens, 32).expand(2, -1, -1)
    mask = torch.ones(2, 3 + layout.num_tokens, dtype=torch.bool)
    torch.manual_seed(0)
    head = KeyPoseHead(width=32, prototypes=2, anchors=False, templates="all")
    with torch.no_grad():
        head.proto_pos.copy_(torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, -0.05]]))
        head.proto_rot.copy_(torch.tensor([1.0, 0, 0, 0, 1, 0]).expand(2, 6))
    before = {k: v.clone() for k, v in head.state_dict().items()}
    start = head.distribution(features, mask, obs)
    assert torch.allclose(start["frame_logp"][..., 0], start["frame_logp"][..., 1])  # zero: no template's own
    cand = start["candidates"].detach()  # [B, K, A, F1, P, 7]; frames: world, goal, obj, tcp, obj, tcp (axes)
    target = torch.stack([cand[0, 0, 0, 2, 0], cand[1, 0, 0, 3, 1]])[:, None]  # obj with 0; tcp with 1
    opt = torch.optim.Adam(head.parameters(), lr=0.02)
    for _ in range(200):
        dist = head.distribution(features, mask, obs)
        err = keypose_errors(dist["candidates"], target[..., None, None, None, :])
        loss = -torch.logsumexp((joint_logp(dist) - err).flatten(-3), -1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    p = head.distribution(features, mask, obs)["frame_logp"].exp()[0, 0]  # [F1, P]
    assert p[[2, 4], 0].sum() > 0.9 and p[3, 1] > 0.9
    # saved before 2026-12-24: no template_frame; it loads at zero, the same distribution
    old = {k: v for k, v in before.items() if k != "template_frame"}
    loaded = KeyPoseHead(width=32, prototypes=2, anchors=False, templates="all")
    loaded.load_state_dict(old)
    assert (loaded.template_frame == 0).all()
    assert torch.allclose(loaded.distribution(features, mask, obs)["frame_logp"], start["frame_logp"])


def _drawing_obs(batch=2):
    """A DrawTriangle-like observation: the stick's tcp, the goal's pose, the corners."""
    verts = torch.tensor([0.1, 0.0, 0.02, 0.3, 0.0, 0.02, 0.2, 0.2, 0.02])
    tcp = torch.tensor([0.0, 0.0, 0.12, 0.0, 1.0, 0.0, 0.0])
    return TensorDict({"agent": {"qpos": torch.zeros(batch, 7)},
                       "extra": {"tcp_pose": tcp.expand(batch, 7).clone(),
                                 "goal_pose": torch.tensor([0.2, 0.07, 0.01, 1.0, 0, 0, 0]).expand(batch, 7).clone(),
                                 "vertices": verts.expand(batch, 9).clone()}}, [batch])


def test_each_point_of_a_point_set_is_a_frame_of_its_own():
    obs = _drawing_obs()
    layout = frame_layout(obs, max_entry_dim=32)
    assert layout.keys[-3:] == [("extra", "vertices")] * 3 and layout.point == [-1, -1, 0, 1, 2]
    assert layout.full_pose == [True, True, False, False, False]
    # tokens in sorted key order: agent/qpos, goal_pose, tcp_pose, vertices: the three share one token
    assert layout.token_index == [1, 2, 3, 3, 3]
    head = KeyPoseHead(width=32)
    dist = head.distribution(torch.randn(2, 4 + 4, 32), torch.ones(2, 8, dtype=torch.bool), obs)
    ref = dist["frames"]  # the world, goal, tcp, three corners, then the full poses' axis twins
    assert torch.allclose(ref[0, 3:6, :3], obs["extra", "vertices"][0].reshape(3, 3))
    # one name token, three pointer keys: the point's index tells the corners apart
    logp = dist["frame_logp"][0, 0, 3:6, 0]
    assert len(set(logp.tolist())) == 3


def test_a_point_frames_prediction_moves_with_its_point():
    obs = _drawing_obs(1)
    head = KeyPoseHead(width=32, anchors=False)
    with torch.no_grad():
        head.proto_pos.zero_()  # every template on its frame (the corner) itself
        head.template_used[0] = True
    features, mask = torch.randn(1, 8, 32), torch.ones(1, 8, dtype=torch.bool)
    dist = head.distribution(features, mask, obs)
    corner = 3 + int(dist["frame_logp"][0, 0, 3:6, 0].argmax())
    shifted = obs.clone()
    move = torch.tensor([0.05, -0.03, 0.0])
    verts = shifted["extra", "vertices"].reshape(1, 3, 3)
    shifted["extra", "vertices"] = (verts + move).reshape(1, 9)
    cand = dist["candidates"][0, 0, 0, corner, 0, :3]
    moved = head.distribution(features, mask, shifted)["candidates"][0, 0, 0, corner, 0, :3]
    assert torch.allclose(moved - cand, move, atol=1e-6)


def test_each_task_gets_its_turn_at_the_templates():
    """A task with many distinct key poses (a long push, waypoint by waypoint) does not take
    every seeded template: the parts (one per task) seed in turn, so the task with few key
    poses has each of them covered within the same budget."""
    quat = torch.tensor([0.0, 1.0, 0.0, 0.0])

    def part(offsets):  # one sample per key pose, the object at the origin
        n = len(offsets)
        obs = {"extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0, 0.3]), quat]).expand(n, 7),
                         "obj_pose": torch.cat([torch.zeros(3), quat]).expand(n, 7)}}
        chunk = torch.cat([offsets, quat.expand(n, 4), torch.ones(n, 1)], -1)[:, None]
        return TensorDict({"observation": obs, "action_chunk": chunk}, [n])

    many = part(torch.stack([torch.tensor([0.05 * i, 0.3, 0.0]) for i in range(20)]))
    few = part(torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, 0.15]]))
    head = KeyPoseHead(width=32, prototypes=16)  # 8 templates for the base
    with pytest.warns(UserWarning, match=r"\(part 0 6 of more\)"):  # the long push: 6 of its 20
        head.fit_targets([many, few])
    templates = head.proto_pos[head.template_used]
    for offset in few["action_chunk"][:, 0, :3]:
        assert (templates - offset).norm(dim=-1).min() < 1e-6
    assert head.template_used.sum() == 8


def test_holding_anchors_move_the_held_object_to_where_the_demo_put_it():
    """``anchors="holding"``: while the fingers hold an object the tcp is no candidate and a
    template seeded from such a key pose is the object's target, so a different grip (the
    object turned and shifted in the hand) still puts the object where the demo did."""
    quat = torch.tensor([0.0, 1.0, 0.0, 0.0])  # the gripper pointing down
    tcp = torch.cat([torch.tensor([0.1, 0.0, 0.1]), quat])
    obj = torch.tensor([0.1, 0.0, 0.08, 1.0, 0, 0, 0])  # 2 cm below the tcp, in the hand
    qpos = torch.zeros(1, 9)
    qpos[0, -2:] = 0.02  # closed on a 4 cm cube
    goal = torch.tensor([[0.3, 0.2, 0.2]])  # the template is seeded relative to the goal (nearest)
    obs = TensorDict({"agent": {"qpos": qpos}, "extra": {"tcp_pose": tcp[None], "obj_pose": obj[None],
                                                         "goal_pos": goal}}, [1])
    target = torch.cat([torch.tensor([0.3, 0.2, 0.25]), quat, torch.tensor([-1.0])])  # keep holding it
    part = TensorDict({"observation": obs, "action_chunk": target[None, None]}, [1])
    head = KeyPoseHead(width=32, prototypes=4, anchors="holding", templates="seeded")
    head.fit_targets([part])
    assert head.template_used.sum() == 1
    layout = frame_layout(obs, 32)
    features = torch.randn(1, 3 + layout.num_tokens, 32)
    mask = torch.ones(1, 3 + layout.num_tokens, dtype=torch.bool)
    dist = head.distribution(features, mask, obs)
    assert dist["anchor_logp"].exp()[0, 0, 0] == 0 and not dist["tcp_allowed"].any()
    # in this observation the seeded template with the object as anchor gives the demo's target
    best = dist["candidates"][0, 0, 1, :, head.template_used.nonzero()[0, 0]]  # [F1, 7]
    assert (best[:, :3] - target[:3]).norm(dim=-1).min() < 1e-5
    # the object now sits 1 cm further down in the hand and turned about the tcp's axis
    turned = torch.tensor([math.cos(0.2), 0.0, 0.0, math.sin(0.2)])
    grip = obs.clone()
    grip["extra", "obj_pose"] = torch.cat([obj[:3] - torch.tensor([0.0, 0.0, 0.01]), turned])[None]
    dist = head.distribution(features, mask, grip)
    cand = dist["candidates"][0, 0, 1, :, head.template_used.nonzero()[0, 0]]
    # where each candidate tcp pose puts the object (tcp^-1 * object as it is now)
    in_hand = pose_mul(pose_inv(grip["extra", "tcp_pose"][0]), grip["extra", "obj_pose"][0])
    placed = pose_mul(cand, in_hand.expand_as(cand))
    demo_placed = pose_mul(target[:7], pose_mul(pose_inv(tcp), obj))
    assert (placed[:, :3] - demo_placed[:3]).norm(dim=-1).min() < 1e-5
    # without an object in the hand the tcp is a candidate again
    free = obs.clone()
    free["agent", "qpos"][0, -2:] = 0.04
    assert head.distribution(features, mask, free)["tcp_allowed"].all()


def _seed_part(offsets, gripper=1.0, episodes=None, keyframes=None):
    """Training samples with the object at the origin, one per key pose ``offsets [n, 3]``."""
    quat = torch.tensor([0.0, 1.0, 0.0, 0.0])
    n = len(offsets)
    obs = {"extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0, 0.3]), quat]).expand(n, 7),
                     "obj_pose": torch.cat([torch.zeros(3), quat]).expand(n, 7)}}
    chunk = torch.cat([offsets, quat.expand(n, 4), torch.full((n, 1), gripper)], -1)[:, None]
    td = TensorDict({"observation": obs, "action_chunk": chunk}, [n])
    if episodes is not None:
        td["episode"], td["keyframe"] = episodes, keyframes
    return td


def test_a_task_seeds_at_most_one_template_per_key_frame():
    """Key poses that vary from demo to demo beyond the seeding tolerance (a grasp turning
    with the cube's yaw) get no template per variant: a task seeds at most as many templates
    as one of its demos has key frames, and the free ones stay for the others."""
    offsets = torch.stack([torch.tensor([0.03 * i, 0.0, 0.05 + 0.1 * (i % 2)]) for i in range(10)])
    episodes = torch.arange(10) // 2  # 5 demos, 2 key frames each (observation indices 20 and 40)
    keyframes = torch.tensor([20, 40]).repeat(5)
    head = KeyPoseHead(width=32, prototypes=16)
    head.fit_targets([_seed_part(offsets, episodes=episodes, keyframes=keyframes)])
    assert head.template_used.sum() == 2
    unbounded = KeyPoseHead(width=32, prototypes=16)  # samples that do not say: up to half the free ones
    with pytest.warns(UserWarning, match="part 0 8 of more"):  # 10 distinct key poses
        unbounded.fit_targets([_seed_part(offsets)])
    assert unbounded.template_used.sum() == 8


def test_a_session_short_of_templates_names_the_tasks_left_without_one_per_key_frame():
    """fsail15's ten base tasks ask for 64 templates and the base session may seed 32 of the
    64: the tasks with the most key frames got 3 of 6-13 and failed. Running out warns, naming
    each task short and the setting to raise; with enough templates nothing is said."""
    episodes = torch.arange(6) // 3  # 2 demos, 3 distinct key frames each
    keyframes = torch.tensor([10, 20, 30]).repeat(2)

    def part(x):
        offsets = torch.stack([torch.tensor([x, 0.05 * i, 0.1]) for i in range(3)]).repeat(2, 1)
        return _seed_part(offsets, episodes=episodes, keyframes=keyframes)

    small = KeyPoseHead(width=32, prototypes=8)  # a session's share: 4, for 2 tasks x 3 key frames
    with pytest.warns(UserWarning, match=r"Push 2 of 3, Pull 2 of 3.*keypose_prototypes"):
        small.fit_targets([part(0.0), part(0.3)], names=["Push", "Pull"])
    assert small.template_used.sum() == 4
    large = KeyPoseHead(width=32, prototypes=16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        large.fit_targets([part(0.0), part(0.3)], names=["Push", "Pull"])
    assert large.template_used.sum() == 6


def test_a_template_closes_the_gripper_with_its_demos_command():
    """ManiSkill's LiftPegUpright planner closes at -0.6 (the peg pivots upright in a loose
    grip); a template seeded from such a key pose sends -0.6, not -1."""
    head = KeyPoseHead(width=32, prototypes=4, min_move=None)
    head.fit_targets([_seed_part(torch.tensor([[0.0, 0.0, 0.02]]), gripper=-0.6)])
    slot = int(head.template_used.nonzero()[0])
    assert head.proto_closed[slot].item() == pytest.approx(-0.6)
    obs = _obs(batch=2)
    layout = frame_layout(obs, 32)
    pred = head(torch.randn(2, 3 + layout.num_tokens, 32), torch.ones(2, 3 + layout.num_tokens, dtype=torch.bool), obs)
    assert torch.allclose(pred[..., 7], torch.tensor(-0.6))
    # a head saved before the buffer existed loads with the -1 it sent then
    state = {k: v for k, v in head.state_dict().items() if k != "proto_closed"}
    old = KeyPoseHead(width=32, prototypes=4)
    old.load_state_dict(state)
    assert (old.proto_closed == -1).all()


def test_the_object_in_the_fingers_is_no_reference_frame():
    """With ``held_frames=False`` the object the fingers hold gives no frame (its own pose or
    its position with the world's axes) while held, and is one again once let go; the
    templates are seeded from the frames that remain (here the tcp's position)."""
    obs = _obs(batch=2)
    obs["extra", "obj_pose"][:, :3] = obs["extra", "tcp_pose"][:, :3] - torch.tensor([0.0, 0.0, 0.08])
    obs["agent", "qpos"][:, -2:] = torch.tensor([[0.02, 0.02], [0.04, 0.04]])  # holding; open
    layout = frame_layout(obs, 32)
    features = torch.randn(2, 3 + layout.num_tokens, 32)
    mask = torch.ones(2, 3 + layout.num_tokens, dtype=torch.bool)
    # reference frames: the world, goal_pos, obj_pose, tcp_pose, then obj's and tcp's positions
    for held_frames, held_p in ((False, 0.0), (True, None)):
        head = KeyPoseHead(width=32, held_frames=held_frames)
        p = frame_marginal(head.distribution(features, mask, obs))[:, 0]  # [B, F1]
        assert (p[1, [2, 4]] > 0).all()
        assert (p[0, [2, 4]] == held_p).all() if held_p is not None else (p[0, [2, 4]] > 0).all()
    head = KeyPoseHead(width=32, prototypes=4, held_frames=False)
    obs["extra", "goal_pos"][:] = torch.tensor([0.5, 0.5, 0.02])  # far: the tcp, 0.2 m dearer, is nearer
    target = torch.tensor([0.0, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0, -1.0])  # 10 cm below the tcp
    head.fit_targets([TensorDict({"observation": obs[:1], "action_chunk": target.expand(1, 1, 8)}, [1])])
    slot = int(head.template_used.nonzero()[0])
    assert torch.allclose(head.proto_pos[slot], torch.tensor([0.0, 0.0, -0.1]), atol=1e-6)  # from the tcp, not the peg


def test_an_entry_at_the_held_objects_position_is_that_object():
    """ManiSkill's PokeCube-v1 reports the peg's position as ``goal_pos``: while the peg is
    held that entry moves with the tcp too, so it is no reference frame either."""
    obs = _obs(batch=2)
    obs["extra", "obj_pose"][:, :3] = obs["extra", "tcp_pose"][:, :3] - torch.tensor([0.0, 0.0, 0.08])
    obs["extra", "goal_pos"][:] = obs["extra", "obj_pose"][:, :3]
    obs["agent", "qpos"][:, -2:] = torch.tensor([[0.02, 0.02], [0.04, 0.04]])  # holding; open
    layout = frame_layout(obs, 32)
    features = torch.randn(2, 3 + layout.num_tokens, 32)
    mask = torch.ones(2, 3 + layout.num_tokens, dtype=torch.bool)
    p = frame_marginal(KeyPoseHead(width=32).distribution(features, mask, obs))[:, 0]
    assert (p[0, [1, 2, 4]] == 0).all() and (p[0, [3, 5]] > 0).all()  # goal_pos and obj out, the tcp in
    assert (p[1, 1:] > 0).all()  # let go: every frame again


def _ball_and_goal(goal_xy):
    n = len(goal_xy)
    down = torch.tensor([0.0, 1.0, 0.0, 0.0])
    return TensorDict({"agent": {"qpos": torch.full((n, 9), 0.04)},  # open: nothing held
                       "extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0.3, 0.2]), down]).expand(n, 7).clone(),
                                 "ball_pose": torch.tensor([0.0, 0.5, 0.035, 1, 0, 0, 0]).expand(n, 7).clone(),
                                 "goal_pos": torch.cat([goal_xy, torch.full((n, 1), 0.001)], -1)}}, [n])


def test_a_toward_frame_turns_a_strike_with_the_goals_direction():
    """With ``toward_frames`` a key pose seeded behind the ball, on the line from the goal,
    stays on that line when the goal lies elsewhere: the template is the toward frame's."""
    goals = torch.tensor([[0.0, -1.0], [0.6, -0.8]])  # straight down the table; off to one side
    obs = _ball_and_goal(goals)
    ball = obs["extra", "ball_pose"][:, :3]
    line = torch.nn.functional.normalize(obs["extra", "goal_pos"][:, :2] - ball[:, :2], dim=-1)
    behind = torch.cat([ball[:, :2] - 0.08 * line, ball[:, 2:]], -1)  # 8 cm behind the ball
    yaw = torch.atan2(line[:, 1], line[:, 0])  # the fingers turned to face the goal, pointing down
    facing = torch.stack([torch.cos(yaw / 2), torch.zeros(2), torch.zeros(2), torch.sin(yaw / 2)], -1)
    down = torch.tensor([0.0, 1.0, 0.0, 0.0]).expand(2, 4)
    rot = pose_mul(torch.cat([torch.zeros(2, 3), facing], -1), torch.cat([torch.zeros(2, 3), down], -1))[:, 3:]
    head = KeyPoseHead(width=32, prototypes=8, anchors=False, toward_frames=True)
    targets = torch.cat([behind, rot, torch.ones(2, 1)], -1)
    head.fit_targets([TensorDict({"observation": obs, "action_chunk": targets[:, None]}, [2])])
    assert head.template_used.sum() == 1  # one template covers both: the toward frame's
    assert torch.allclose(head.proto_pos[head.template_used][0], torch.tensor([-0.08, 0.0, 0.0]), atol=1e-5)
    layout = frame_layout(obs, 32)
    features = torch.randn(2, 3 + layout.num_tokens, 32)
    dist = head.distribution(features, torch.ones(2, 3 + layout.num_tokens, dtype=torch.bool), obs)
    # frames: world, ball, goal, tcp, ball and tcp axis twins, then ball -> goal, goal -> ball
    assert dist["frames"].shape[-2] == 8 and 6 in dist["rotating_frames"]
    slot = int(head.template_used.nonzero()[0])
    cand = dist["candidates"][:, 0, 0, 6, slot, :3]
    assert torch.allclose(cand, behind, atol=1e-5)
    # a held ball faces nothing and is faced by nothing
    obs["agent", "qpos"][:, -2:] = 0.02
    obs["extra", "ball_pose"][:, :3] = obs["extra", "tcp_pose"][:, :3] - torch.tensor([0.0, 0.0, 0.03])
    p = frame_marginal(head.distribution(features, torch.ones(2, 3 + layout.num_tokens, dtype=torch.bool), obs))
    assert (p[..., [1, 4, 6, 7]] == 0).all() and (p[..., [2, 3, 5]] > 0).all()
    # without toward frames the same two key poses need a template each
    plain = KeyPoseHead(width=32, prototypes=8, anchors=False)
    plain.fit_targets([TensorDict({"observation": obs, "action_chunk": targets[:, None]}, [2])])
    assert plain.template_used.sum() == 2


def test_one_demo_of_a_strike_on_the_line_is_seeded_in_the_toward_frame():
    """From one demo both the world's axes and the frame facing the goal fit a run-up 8 cm
    behind the ball; the run-up lies on the line through ball and goal, so the toward frame
    wins the tie, and the learned run-up turns with the goal's direction. A key pose off that
    line keeps the world's axes."""
    goal = torch.tensor([[0.5, -0.8]])  # off to one side: the two frames' axes differ
    obs = _ball_and_goal(goal)
    ball = obs["extra", "ball_pose"][:, :3]
    line = torch.nn.functional.normalize(goal - ball[:, :2], dim=-1)
    down = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    side = torch.stack([-line[:, 1], line[:, 0]], -1)
    for offset, toward in ((-0.08 * line, True), (-0.08 * line + 0.05 * side, False)):
        target = torch.cat([ball[:, :2] + offset, ball[:, 2:], down, torch.ones(1, 1)], -1)[:, None]
        part = TensorDict({"observation": obs, "action_chunk": target, "episode": torch.zeros(1, dtype=torch.long),
                           "keyframe": torch.ones(1, dtype=torch.long)}, [1])
        head = KeyPoseHead(width=32, prototypes=8, anchors=False, toward_frames=True)
        assert head._seed_templates([part]) == [0]
        pos = head.proto_pos[0]
        if toward:  # x along ball -> goal: 8 cm back, nothing sideways
            assert torch.allclose(pos, torch.tensor([-0.08, 0.0, 0.0]), atol=1e-5)
        else:  # the world's axes: the offset as it lies
            assert torch.allclose(pos[:2], (offset)[0], atol=1e-5)


def test_toward_frames_in_the_sessions_only_seed_the_strike_there_and_not_in_the_base():
    """``toward_frames="sessions"``: the base session seeds one demo's run-up in the world's
    axes, an incremental session (switched by ``set_session_frames``) in the toward frame; a
    head set to ``True`` or ``False`` keeps its setting."""
    from topic_rl.modules.keypose_head import set_session_frames

    goal = torch.tensor([[0.5, -0.8]])
    obs = _ball_and_goal(goal)
    ball = obs["extra", "ball_pose"][:, :3]
    line = torch.nn.functional.normalize(goal - ball[:, :2], dim=-1)
    target = torch.cat([ball[:, :2] - 0.08 * line, ball[:, 2:], torch.tensor([[0.0, 1, 0, 0, 1]])], -1)[:, None]
    part = TensorDict({"observation": obs, "action_chunk": target, "episode": torch.zeros(1, dtype=torch.long),
                       "keyframe": torch.ones(1, dtype=torch.long)}, [1])
    seeded = {}
    for incremental in (False, True):
        head = KeyPoseHead(width=32, prototypes=8, anchors=False, toward_frames="sessions")
        assert head.toward_frames is False  # off until a session says otherwise
        set_session_frames(head, incremental)
        assert head.toward_frames is incremental
        head._seed_templates([part])
        seeded[incremental] = head.proto_pos[0].clone()
    assert torch.allclose(seeded[True], torch.tensor([-0.08, 0.0, 0.0]), atol=1e-5)  # along ball -> goal
    assert torch.allclose(seeded[False][:2], -0.08 * line[0], atol=1e-5)  # the world's axes
    for fixed in (True, False):
        head = KeyPoseHead(width=32, prototypes=8, toward_frames=fixed)
        set_session_frames(head, not fixed)
        assert head.toward_frames is fixed
    with pytest.raises(ValueError, match="toward_frames must be one of"):
        KeyPoseHead(width=32, prototypes=8, toward_frames="yes")


def test_a_template_covers_a_new_key_pose_only_through_its_own_kind_of_frame():
    """One demo's grasp whose yaw, in the frame facing the other cube, happens to match a base
    template is not covered by it (the object shift breaks that match in training, and the
    grasp would be left without a template): base templates cover through the world's axes,
    so the grasp gets a template of its own."""
    quarter = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # x toward +y
    down = torch.tensor([0.0, 1.0, 0.0, 0.0])
    grasp_rot = pose_mul(torch.cat([torch.zeros(3), quarter]), torch.cat([torch.zeros(3), down]))[3:]
    obs = TensorDict({"agent": {"qpos": torch.full((1, 9), 0.04)},
                      "extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0.0, 0.3]), down])[None],
                                "cubeA_pose": torch.tensor([[0.1, 0.0, 0.02, 1, 0, 0, 0]]),
                                "cubeB_pose": torch.tensor([[0.1, 0.2, 0.02, 1, 0, 0, 0]])}}, [1])  # B along +y of A
    grasp = torch.cat([torch.tensor([0.1, 0.0, 0.02]), grasp_rot, torch.tensor([-1.0])])[None, None]
    part = TensorDict({"observation": obs, "action_chunk": grasp, "episode": torch.zeros(1, dtype=torch.long),
                       "keyframe": torch.ones(1, dtype=torch.long)}, [1])
    head = KeyPoseHead(width=32, prototypes=8, anchors=False, toward_frames=True)
    head.template_used[0] = True  # a base template: the fingers down, in the frame facing B
    head.proto_pos.data[0] = 0.0
    head.proto_rot.data[0] = torch.tensor([1.0, 0, 0, 0, -1, 0])  # the rotation matrix of `down`
    head.proto_gripper.data[0] = -2.0
    assert head._seed_templates([part]) == [1]  # seeded: the base one covers only through B's direction
    assert torch.allclose(matrix_to_quat(rotation_6d_to_matrix(head.proto_rot[1])), grasp_rot, atol=1e-5)


def test_a_grasp_at_the_cubes_origin_is_seeded_in_no_toward_frame():
    """Five demos whose grasp yaw happens to follow the direction to the other cube: a toward
    frame would cover all five with one template, and turn every later grasp with that
    direction. A key pose at a frame's origin has no displacement for a direction to explain,
    so it is seeded with the world's axes."""
    down = torch.tensor([0.0, 1.0, 0.0, 0.0])
    yaws = torch.tensor([0.3, 0.9, 1.5, 2.1, 2.7])  # apart by more than the tolerance
    n = len(yaws)
    turn = torch.stack([torch.cos(yaws / 2), torch.zeros(n), torch.zeros(n), torch.sin(yaws / 2)], -1)
    rots = pose_mul(torch.cat([torch.zeros(n, 3), turn], -1), torch.cat([torch.zeros(n, 3), down.expand(n, 4)], -1))[:, 3:]
    cube_a = torch.tensor([0.1, 0.0, 0.02])
    cube_b = cube_a + 0.2 * torch.stack([torch.cos(yaws), torch.sin(yaws), torch.zeros(n)], -1)
    ident = torch.tensor([1.0, 0, 0, 0]).expand(n, 4)
    obs = TensorDict({"agent": {"qpos": torch.full((n, 9), 0.04)},
                      "extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0.0, 0.3]), down]).expand(n, 7).clone(),
                                "cubeA_pose": torch.cat([cube_a.expand(n, 3), ident], -1),
                                "cubeB_pose": torch.cat([cube_b, ident], -1)}}, [n])
    grasp = torch.cat([cube_a.expand(n, 3), rots, -torch.ones(n, 1)], -1)[:, None]
    part = TensorDict({"observation": obs, "action_chunk": grasp, "episode": torch.arange(n),
                       "keyframe": torch.ones(n, dtype=torch.long)}, [n])
    head = KeyPoseHead(width=32, prototypes=8, anchors=False, toward_frames=True)
    assert head._seed_templates([part]) == [0]  # one key frame per demo: one template
    seeded = matrix_to_quat(rotation_6d_to_matrix(head.proto_rot[0]))
    assert (seeded * rots).sum(-1).abs().max() > 1 - 1e-5  # one demo's own rotation, in the world's axes
    assert (seeded * rots).sum(-1).abs().min() < 0.99  # so not the others'


def test_a_grasp_that_turns_with_the_object_is_seeded_in_its_own_axes():
    """Five demos of a peg lying at yaws far apart, grasped across its axis: in the world's
    axes each grasp is a template of its own (the task's budget of one per key frame leaves
    four uncovered); in the peg's own axes one template is every demo's grasp."""
    down = torch.tensor([0.0, 1.0, 0.0, 0.0])
    yaws = torch.tensor([0.3, 0.9, 1.5, 2.1, 2.7])  # apart by more than the tolerance
    n = len(yaws)
    turn = torch.cat([torch.zeros(n, 3), torch.stack([torch.cos(yaws / 2), torch.zeros(n), torch.zeros(n),
                                                        torch.sin(yaws / 2)], -1)], -1)
    peg = turn.clone()
    peg[:, :3] = torch.tensor([0.1, -0.1, 0.02])
    in_peg = torch.cat([torch.tensor([-0.05, 0.0, 0.0]), down])  # 5 cm behind the centre, fingers down
    grasp = pose_mul(peg, in_peg.expand(n, 7))
    obs = TensorDict({"agent": {"qpos": torch.full((n, 9), 0.04)},
                      "extra": {"tcp_pose": torch.cat([torch.tensor([0.0, 0.0, 0.3]), down]).expand(n, 7).clone(),
                                "peg_pose": peg}}, [n])
    part = TensorDict({"observation": obs, "action_chunk": torch.cat([grasp, -torch.ones(n, 1)], -1)[:, None],
                       "episode": torch.arange(n), "keyframe": torch.ones(n, dtype=torch.long)}, [n])
    head = KeyPoseHead(width=32, prototypes=8, anchors=False)
    assert head._seed_templates([part]) == [0]
    template = torch.cat([head.proto_pos[0], matrix_to_quat(rotation_6d_to_matrix(head.proto_rot[0]))])
    assert keypose_errors(template, in_peg) < 1e-3  # the grasp in the peg's axes
    # the head's candidate in the peg's own frame is each demo's grasp
    dist = head.distribution(torch.zeros(n, 2 + frame_layout(obs, 32).num_tokens, 32),
                             torch.ones(n, 2 + frame_layout(obs, 32).num_tokens, dtype=torch.bool), obs)
    peg_frame = 1 + frame_layout(obs, 32).keys.index(("extra", "peg_pose"))
    assert keypose_errors(dist["candidates"][:, 0, 0, peg_frame, 0], grasp).max() < 1e-3
    assert head.template_axes[0] == OBJECT_AXES  # and kept to an object's own axes
    tcp_frame = 1 + frame_layout(obs, 32).keys.index(("extra", "tcp_pose"))
    assert (dist["frame_logp"][:, 0, tcp_frame, 0] < MASKED_LOGP).all()


def _turned_tcps(yaws, height):
    """``[n, 7]``: tcps at (0.1, 0, ``height``), fingers down, turned about the vertical by ``yaws``."""
    n = len(yaws)
    turn = torch.cat([torch.zeros(n, 3), torch.stack([torch.cos(yaws / 2), torch.zeros(n), torch.zeros(n),
                                                        torch.sin(yaws / 2)], -1)], -1)
    tcp = pose_mul(turn, torch.cat([torch.zeros(3), torch.tensor([0.0, 1.0, 0.0, 0.0])]).expand(n, 7))
    tcp[:, :3] = torch.tensor([0.1, 0.0, height])
    return tcp


def test_a_release_where_the_gripper_is_is_one_template_in_the_tcps_axes():
    """StackCube's last key pose opens the gripper where it is, whatever its yaw (the cube's,
    up to its symmetry, from the grasp): in the world's axes each demo's is a template of its
    own, in the cube's axes two demos share one; in the tcp's own axes one template (the
    identity) is all of them. Kept to the tcp's frame, it is not
    applied in the released cube's frame at the same place (whose axes would turn the
    gripper up: what made StackCube fall from 0.95 to 0.75 at 5 shots)."""
    yaws = torch.tensor([0.3, 0.9, 1.5, 2.1, 2.7])
    n, tcp = len(yaws), _turned_tcps(yaws, 0.06)
    # just let go (open fingers); the cube grasped at another of its four symmetric yaws in some
    quarter = yaws + math.pi / 2 * torch.tensor([0.0, 1, 2, 3, 1])
    cube = torch.cat([torch.tensor([0.1, 0.0, 0.06]).expand(n, 3), torch.cos(quarter / 2)[:, None],
                      torch.zeros(n, 2), torch.sin(quarter / 2)[:, None]], -1)
    obs = TensorDict({"agent": {"qpos": torch.full((n, 9), 0.04)},
                      "extra": {"tcp_pose": tcp, "cubeA_pose": cube}}, [n])
    part = TensorDict({"observation": obs, "action_chunk": torch.cat([tcp, torch.ones(n, 1)], -1)[:, None],
                       "episode": torch.arange(n), "keyframe": torch.ones(n, dtype=torch.long)}, [n])
    head = KeyPoseHead(width=32, prototypes=8, anchors=False)
    assert head._seed_templates([part]) == [0]
    template = torch.cat([head.proto_pos[0], matrix_to_quat(rotation_6d_to_matrix(head.proto_rot[0]))])
    assert keypose_errors(template, torch.tensor([0.0, 0, 0, 1, 0, 0, 0])) < 1e-3
    assert head.template_axes[0] == TCP_AXES
    layout = frame_layout(obs, 32)
    dist = head.distribution(torch.zeros(n, 2 + layout.num_tokens, 32),
                             torch.ones(n, 2 + layout.num_tokens, dtype=torch.bool), obs)
    tcp_frame = 1 + layout.keys.index(("extra", "tcp_pose"))
    assert torch.allclose(dist["frame_logp"][:, 0, tcp_frame, 0], torch.zeros(n), atol=1e-6)  # the tcp's only
    assert keypose_errors(head.predict(dist)[:, 0, :7], tcp).max() < 1e-3  # open where it is


def test_a_lift_nearest_an_object_is_not_seeded_in_the_tcps_axes():
    """Five lifts of 30 cm from tcps at yaws far apart, with open fingers (the object, not
    the tcp, is the nearest frame): in the tcp's own axes one template would be all of them,
    but "30 cm up from where the tcp is" is reached and then chosen again (LiftPegUpright's
    base session fell from 0.92 to 0.00 so): only a key pose at the tcp or nearest it is
    seeded in its axes."""
    n, tcp = 5, _turned_tcps(torch.tensor([0.3, 0.9, 1.5, 2.1, 2.7]), 0.05)
    lift = tcp.clone()
    lift[:, 2] = 0.35
    obs = TensorDict({"agent": {"qpos": torch.full((n, 9), 0.04)},
                      "extra": {"tcp_pose": tcp, "obj_pose": torch.tensor([0.3, 0.2, 0.02, 1, 0, 0, 0]).expand(n, 7)}}, [n])
    part = TensorDict({"observation": obs, "action_chunk": torch.cat([lift, torch.ones(n, 1)], -1)[:, None],
                       "episode": torch.arange(n), "keyframe": torch.ones(n, dtype=torch.long)}, [n])
    head = KeyPoseHead(width=32, prototypes=8, anchors=False)
    assert head._seed_templates([part]) == [0]
    assert head.template_axes[0] != TCP_AXES
