import torch
from tensordict import TensorDict

from topic_rl.objectives.keypose import shift_objects


def _stack_scene(tcp, cube_a, cube_b, target):
    """One StackCube-like sample: positions (3,) each, the next key pose's position."""
    quat = torch.tensor([1.0, 0, 0, 0])
    extra = {
        "tcp_pose": torch.cat([tcp, quat]),
        "cubeA_pose": torch.cat([cube_a, quat]),
        "cubeB_pose": torch.cat([cube_b, quat]),
        "tcp_to_cubeA_pos": cube_a - tcp,
        "tcp_to_cubeB_pos": cube_b - tcp,
        "cubeA_to_cubeB_pos": cube_b - cube_a,
    }
    chunk = torch.cat([target, quat, torch.ones(1)])[None]
    return TensorDict({"observation": {"extra": extra}, "action_chunk": chunk}, [])


def _pos(td, name):
    return td["observation", "extra", name][..., :3]


def test_objects_move_apart_and_targets_follow_their_object():
    t = torch.tensor
    scenes = torch.stack([
        # start: nothing near the tcp, next key pose above cube A -> both cubes move, the target with A
        _stack_scene(t([0.0, 0, 0.3]), t([0.1, 0.1, 0.02]), t([-0.1, -0.1, 0.02]), t([0.1, 0.1, 0.08])),
        # cube A in the hand, next key pose above cube B -> A stays with the tcp, B moves, target with B
        _stack_scene(t([0.0, 0, 0.2]), t([0.0, 0, 0.19]), t([-0.1, -0.1, 0.02]), t([-0.1, -0.1, 0.07])),
        # A held right above B, release there: the target lies by B but is anchored on A -> B stays
        _stack_scene(t([0.0, 0, 0.07]), t([0.0, 0, 0.06]), t([0.0, 0, 0.02]), t([0.0, 0, 0.07])),
    ])
    before = scenes.clone()
    shift_objects(scenes, 0.05, generator=torch.Generator().manual_seed(0))
    moved_a = _pos(scenes, "cubeA_pose") - _pos(before, "cubeA_pose")
    moved_b = _pos(scenes, "cubeB_pose") - _pos(before, "cubeB_pose")
    moved_target = scenes["action_chunk"][:, 0, :3] - before["action_chunk"][:, 0, :3]
    assert torch.equal(_pos(scenes, "tcp_pose"), _pos(before, "tcp_pose"))
    assert (moved_a[..., 2] == 0).all() and (moved_b[..., 2] == 0).all()  # on the table
    # sample 0: each cube its own shift, the target A's
    assert moved_a[0].abs().sum() > 0 and moved_b[0].abs().sum() > 0
    assert not torch.allclose(moved_a[0], moved_b[0])
    assert torch.allclose(moved_target[0], moved_a[0])
    # sample 1: the held cube stays, B and the target move together
    assert torch.equal(moved_a[1], torch.zeros(3)) and moved_b[1].abs().sum() > 0
    assert torch.allclose(moved_target[1], moved_b[1])
    # sample 2: nothing may move
    assert torch.equal(moved_a[2], torch.zeros(3)) and torch.equal(moved_b[2], torch.zeros(3))
    assert torch.equal(moved_target[2], torch.zeros(3))
    # relative entries agree with the moved positions
    extra = scenes["observation", "extra"]
    assert torch.allclose(extra["tcp_to_cubeA_pos"], _pos(scenes, "cubeA_pose") - _pos(scenes, "tcp_pose"))
    assert torch.allclose(extra["cubeA_to_cubeB_pos"], _pos(scenes, "cubeB_pose") - _pos(scenes, "cubeA_pose"))
    # rotations and the gripper are untouched
    assert torch.equal(extra["cubeA_pose"][..., 3:], before["observation", "extra", "cubeA_pose"][..., 3:])
    assert torch.equal(scenes["action_chunk"][..., 3:], before["action_chunk"][..., 3:])


def test_entries_near_each_other_move_as_one():
    """A goal defined on a receptacle keeps its place on it (PlugCharger's goal_pose)."""
    quat = torch.tensor([1.0, 0, 0, 0])
    extra = {
        "tcp_pose": torch.cat([torch.tensor([0.0, 0, 0.3]), quat]).expand(8, 7),
        "receptacle_pose": torch.cat([torch.tensor([0.2, 0, 0.1]), quat]).expand(8, 7),
        "goal_pose": torch.cat([torch.tensor([0.17, 0, 0.1]), quat]).expand(8, 7),
        "charger_pose": torch.cat([torch.tensor([-0.1, 0.1, 0.02]), quat]).expand(8, 7),
    }
    chunk = torch.cat([torch.tensor([-0.1, 0.1, 0.05]), quat, torch.ones(1)]).expand(8, 1, 8)
    td = TensorDict({"observation": {"extra": extra}, "action_chunk": chunk}, [8])
    shift_objects(td, 0.05, generator=torch.Generator().manual_seed(1))
    e = td["observation", "extra"]
    gap = e["goal_pose"][:, :3] - e["receptacle_pose"][:, :3]
    assert torch.allclose(gap, torch.tensor([-0.03, 0, 0]).expand(8, 3), atol=1e-6)
    assert (e["receptacle_pose"][:, :2] != torch.tensor([0.2, 0])).any()


def _triangle(tcp, target, n):
    """DrawTriangle-like samples: the stick at ``tcp``, the corners, the next key pose."""
    quat = torch.tensor([0.0, 1.0, 0, 0])
    verts = torch.tensor([[0.1, 0.0, 0.02], [0.3, 0.0, 0.02], [0.2, 0.2, 0.02]])
    extra = {"tcp_pose": torch.cat([tcp, quat]).expand(n, 7), "vertices": verts.flatten().expand(n, 9),
             "tcp_to_verts_pos": (verts - tcp).flatten().expand(n, 9)}
    chunk = torch.cat([target, quat, torch.ones(1)]).expand(n, 1, 8)
    return TensorDict({"observation": {"extra": extra}, "action_chunk": chunk}, [n]), verts


def test_a_point_set_moves_and_turns_as_one_shape_with_its_relative_vectors():
    """A drawn triangle's corners (DrawTriangle's extra/vertices) keep their form, turned about
    the vertical as ManiSkill turns the shape; a key pose above a corner moves with it."""
    tcp = torch.tensor([0.0, 0.0, 0.12])
    td, verts = _triangle(tcp, torch.tensor([0.1, 0.0, 0.07]), 6)
    chunk = td["action_chunk"].clone()
    shift_objects(td, 0.1, generator=torch.Generator().manual_seed(0))
    e = td["observation", "extra"]
    new = e["vertices"].reshape(6, 3, 3)
    moved = new - verts
    assert (moved[..., 2] == 0).all() and moved.abs().sum() > 0
    assert not torch.allclose(moved, moved[:, :1].expand(6, 3, 3), atol=1e-3)  # turned, not only shifted
    sides = (new[:, :, None] - new[:, None]).norm(dim=-1)
    assert torch.allclose(sides, (verts[:, None] - verts[None]).norm(dim=-1).expand(6, 3, 3), atol=1e-6)
    assert torch.allclose(td["action_chunk"][:, 0, :3] - chunk[:, 0, :3], moved[:, 0], atol=1e-6)
    assert torch.allclose(e["tcp_to_verts_pos"], (new - tcp).reshape(6, 9), atol=1e-6)


def test_the_corner_under_the_stick_stays_there_while_its_shape_turns():
    """Drawing from corner 0 to corner 1: the shape turns on the corner the tcp touches, so the
    phase ("at corner 0, go to corner 1") is seen at every turn of the shape."""
    td, verts = _triangle(torch.tensor([0.1, 0.0, 0.022]), torch.tensor([0.3, 0.0, 0.022]), 8)
    shift_objects(td, 0.1, generator=torch.Generator().manual_seed(0))
    new = td["observation", "extra", "vertices"].reshape(8, 3, 3)
    assert torch.allclose(new[:, 0], verts[0].expand(8, 3), atol=1e-6)
    assert (new[:, 1] - verts[1]).norm(dim=-1).max() > 0.05
    assert torch.allclose(td["action_chunk"][:, 0, :3], new[:, 1] + torch.tensor([0, 0, 0.002]), atol=1e-6)


def test_an_object_beside_a_point_set_gets_its_own_shift():
    """Only a point set's own points are one shape: an object elsewhere moves on its own."""
    quat = torch.tensor([1.0, 0, 0, 0])
    verts = torch.tensor([[0.1, 0.0, 0.02], [0.3, 0.0, 0.02], [0.2, 0.2, 0.02]])
    extra = {"tcp_pose": torch.cat([torch.tensor([0.0, 0, 0.3]), quat]).expand(16, 7),
             "vertices": verts.flatten().expand(16, 9),
             "obj_pose": torch.cat([torch.tensor([-0.2, -0.2, 0.02]), quat]).expand(16, 7)}
    chunk = torch.cat([verts[0] + torch.tensor([0, 0, 0.05]), quat, torch.ones(1)]).expand(16, 1, 8)
    td = TensorDict({"observation": {"extra": extra}, "action_chunk": chunk}, [16])
    shift_objects(td, 0.1, generator=torch.Generator().manual_seed(0))
    e = td["observation", "extra"]
    shape_shift = e["vertices"].reshape(16, 3, 3)[:, 0] - verts[0]
    obj_shift = e["obj_pose"][:, :3] - torch.tensor([-0.2, -0.2, 0.02])
    assert obj_shift.abs().sum() > 0 and shape_shift.abs().sum() > 0
    assert not torch.allclose(shape_shift, obj_shift, atol=1e-4)


def _poke_scene(target, n=16):
    """PokeCube-like samples: a peg held 9 cm ahead of the tcp (fingers closed on it), the cube
    30 cm away, and the next key pose at ``target``."""
    quat = torch.tensor([1.0, 0, 0, 0])
    tcp, peg, cube = torch.tensor([0.0, 0, 0.08]), torch.tensor([0.09, 0, 0.08]), torch.tensor([0.3, 0.15, 0.02])
    extra = {"tcp_pose": torch.cat([tcp, quat]).expand(n, 7), "peg_pose": torch.cat([peg, quat]).expand(n, 7),
             "cube_pose": torch.cat([cube, quat]).expand(n, 7)}
    qpos = torch.zeros(n, 9)
    qpos[:, -2:] = 0.0125  # closed on the 2.5 cm peg
    chunk = torch.cat([target, quat, -torch.ones(1)]).expand(n, 1, 8)
    return TensorDict({"observation": {"extra": extra, "agent": {"qpos": qpos}}, "action_chunk": chunk}, [n])


def test_the_held_tool_stays_in_the_hand_and_a_sideways_carry_moves_with_the_cube():
    """The object in the fingers (by the joint state, however far its frame lies from the
    tcp) stays with the tcp; a sideways carry is the cube's, and moves with it; a lift is the
    tcp's and does not move. The key-pose head's seeding picks the same frames."""
    from topic_rl.modules.keypose_head import KeyPoseHead

    carry, lift = torch.tensor([0.04, 0.15, 0.09]), torch.tensor([0.005, 0, 0.15])
    for target, frame in ((carry, "cube_pose"), (lift, "tcp_pose")):
        td = _poke_scene(target)
        before = td.clone()
        shift_objects(td, 0.1, generator=torch.Generator().manual_seed(0))
        assert torch.equal(_pos(td, "peg_pose"), _pos(before, "peg_pose"))
        moved_cube = _pos(td, "cube_pose") - _pos(before, "cube_pose")
        moved_target = td["action_chunk"][:, 0, :3] - before["action_chunk"][:, 0, :3]
        assert moved_cube.abs().sum() > 0
        assert torch.allclose(moved_target, moved_cube if frame == "cube_pose" else torch.zeros(3))
        head = KeyPoseHead(width=32, prototypes=4)
        head.fit_targets([before[:1]])
        slot = int(head.template_used.nonzero()[0])
        assert torch.allclose(head.proto_pos[slot], target - _pos(before, frame)[0], atol=1e-6)
