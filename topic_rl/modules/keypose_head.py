"""The key-pose head: encoder features -> the next ``K`` key end-effector poses, each expressed
relative to a frame the observation itself holds.

Frames are the observation's pose-valued state entries (``extra/*_pose``: object, goal, tcp
poses; ``extra/*_pos``: goal positions, with the world's rotation; each point of a point set,
``extra/vertices``: a drawn shape's corners, with the world's rotation), plus the world frame.
Each of them has its own token in the encoder's output, so the head needs no parameter per
frame and a new task's frames (``peg_pose``, ``box_hole_pose``) are usable at once. For each
of its ``K`` key poses the head chooses:

- a **reference frame** F (pointer: a query from the pooled features against a key from each
  frame's token; a learned key for the world): an observed pose, or its position with the
  world's axes (``aligned``: a cube's yaw does not turn a push), or the world. The choice is
  conditioned on the template: each template adds its own learned query (``template_frame``,
  zero at the start), so a phase seeded in the cube's frame can keep to it while another
  phase of the same query is sent from the tcp's;
- an **anchor** A, the thing to move: the tcp itself, or an object frame (the object held:
  its in-hand transform ``A^-1 * tcp`` is read from the current observation, so the tcp
  target follows where the object really is in the hand);
- an **offset** O, one of ``prototypes`` learned templates (position, 6-D rotation and its
  own gripper command), a third discrete choice beside the frame and the anchor: a key pose
  is one of a few templates, offset and gripper together, as RVT's heatmap argmax and
  rotation bins are, so the gripper follows the phase chosen. (A convex mixture of the
  offsets with the gripper read from the features was measured worse and removed:
  docs/experiments/2026-12-17-keypose-templates.md.)

The target is ``tcp* = F * O * (A^-1 * tcp)``, and a gripper command. The offset is one of
a few stored values, not a function of absolute positions, so it cannot extrapolate
with them: moving the objects moves the target by the same amount (one demo generalises to
new object positions), as long as the same frame and offset are chosen.

Training (:class:`~topic_rl.objectives.keypose.KeyPoseLoss`) treats the (anchor, frame,
offset) choice as a mixture of experts; at inference the most likely candidate acts, except
one that would not move: a key frame is never within ``min_move`` of the pose before it
with the same gripper command (:class:`~topic_rl.data.keyposes.KeyframeConfig` drops such
frames), so a candidate at the current tcp pose that leaves the gripper as it is comes from
a policy that lost track of its phase, and the next best one is taken.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> head = KeyPoseHead(width=32, horizon=1, max_entry_dim=32)
    >>> obs = TensorDict({"extra": {"tcp_pose": torch.randn(2, 7), "obj_pose": torch.randn(2, 7)}}, [2])
    >>> head(torch.randn(2, 5 + 2, 32), torch.ones(2, 7, dtype=torch.bool), obs).shape
    torch.Size([2, 1, 8])
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from topic_rl.modules.heads import ChunkHead
from topic_rl.modules.tokenizers import IMAGE_GROUPS, token_names
from topic_rl.poses import (
    OPEN_WIDTH,
    held_objects,
    holdable,
    matrix_to_quat,
    matrix_to_rotation_6d,
    nearest_held,
    pose_inv,
    pose_mul,
    quat_to_matrix,
    rotation_6d_to_matrix,
    standardize,
)

TCP_FRAME = ("extra", "tcp_pose")
COVER_SAMPLES = 1024  # key poses a template's seeding compares, per task and template
FRAME_PRIOR_PENALTY = 0.2  # m: the world's and the tcp's extra distance in the nearest-frame prior
KEYPOSE_DIM = 8
# a template's seed: in the world's axes, an object's own, the tcp's own, a toward frame's
WORLD_KIND, OWN_KIND, TCP_KIND, TOWARD_KIND = 0, 1, 2, 3
# the reference frames a template may use (``KeyPoseHead.template_axes``): any; only the tcp's
# own axes; only an object's own axes (a template seeded in a frame's own axes: its rotation
# is relative to that frame's, and meaningless in another kind of frame)
ANY_AXES, TCP_AXES, OBJECT_AXES = 0, 1, 2
AXES_OF_KIND = (ANY_AXES, OBJECT_AXES, TCP_AXES, ANY_AXES)  # by WORLD/OWN/TCP/TOWARD_KIND
KIND_OF_AXES = (WORLD_KIND, TCP_KIND, OWN_KIND)  # the seed column a template covers through, by its axes
TCP_AXES_RADIUS = 0.01  # m: a key pose this close to the tcp is seeded in the tcp's own axes too
TOWARD_MIN_OFFSET = 0.02  # m: a key pose this close to a frame's vertical axis is seeded in no toward frame there
TOWARD_ALIGNED = 0.25  # a toward seed whose sideways offset is at most this share of its offset along the frame's x
# axis lies on the line through the two objects (a strike's run-up behind the ball): it wins a tie with the world's axes
SAME_BODY_RADIUS = 1e-5  # m: an entry at the held object's position (to float error) is that object
LIFT_RADIUS = 0.02  # m: a key pose sent holding something this close to the tcp in the table's plane lifts or lowers it
KEYPOSE_TEMPLATE_PARAMS = ("proto_pos", "proto_rot", "proto_gripper", "template_frame")  # a template's parameters
QPOS = ("agent", "qpos")
MASKED_LOGP = -1e8  # a joint log-probability below this is a choice masked out (by a -1e9 logit)
TEMPLATES = ("all", "seeded")
ANCHORS = ("held", "holding")  # besides True (any object) and False (the tcp only)
TOWARD = (False, True, "sessions")  # toward frames: never, always, in the incremental sessions only


def template_rows(name: str, templates: torch.Tensor, horizon: int) -> torch.Tensor | None:
    """Which rows of the key-pose head's parameter ``name`` (as in ``named_parameters``)
    belong to the templates ``templates [P]`` (bool): a template's own parameters
    (``KEYPOSE_TEMPLATE_PARAMS``, one row per template) and its choice logits (the rows
    ``k * P + p`` of ``proto_logits``, one per key pose ``k < horizon``); ``None`` for a
    parameter every template shares.

    Example:
        >>> import torch
        >>> template_rows("head.proto_logits.bias", torch.tensor([False, True]), 2).tolist()
        [False, True, False, True]
        >>> template_rows("head.trunk.1.weight", torch.tensor([False, True]), 2) is None
        True
    """
    leaf = name.rsplit(".", 1)[-1]
    if leaf in KEYPOSE_TEMPLATE_PARAMS:
        return templates
    if name.endswith(("proto_logits.weight", "proto_logits.bias")):
        return templates.repeat(horizon)
    return None


def is_frame_entry(key: tuple[str, ...], numel: int) -> bool:
    """A pose-valued state entry: ``extra/<x>_pose`` (7 numbers) or an absolute position
    ``extra/<x>_pos`` (3 numbers; ``<a>_to_<b>_pos`` vectors are relative, not frames)."""
    if len(key) < 2 or key[0] != "extra":
        return False
    name = key[-1]
    if name.endswith("_pose") and numel == 7:
        return True
    return name.endswith("_pos") and numel == 3 and "_to_" not in name


def is_point_set(key: tuple[str, ...], numel: int) -> bool:
    """A list of absolute 3-D points: ``extra/vertices`` or ``extra/<x>_vertices`` / ``_points``
    (``3 k`` numbers; ManiSkill's drawing tasks list the shape's vertices so). Each point is a
    position frame of its own, as a visible point is for RVT's heatmap."""
    if len(key) < 2 or key[0] != "extra" or numel < 3 or numel % 3:
        return False
    name = key[-1]
    return name == "vertices" or name.endswith(("_vertices", "_points"))


def tcp_frame_cost(targets: torch.Tensor, tcp: torch.Tensor, holding: torch.Tensor | None) -> torch.Tensor:
    """``[*B, K]``: the tcp frame's extra distance (m) in the nearest-frame rule by which the
    seeding and the object shift (:func:`~topic_rl.objectives.keypose.shift_objects`) decide
    which frame a key pose ``targets [*B, K, 3]`` is defined in: ``FRAME_PRIOR_PENALTY``
    (the tcp is always near the pose it just reached), and none for a key pose that lifts
    or lowers what the fingers hold (``holding [*B]``; within ``LIFT_RADIUS`` of the tcp
    ``[*B, 3]`` in the table's plane). StackCube's lift is the hand's, not an offset from
    the other cube; PokeCube's carry of the peg, 10-16 cm sideways, goes behind the cube
    wherever the cube is, and is the cube's.

    Example:
        >>> tcp = torch.tensor([[0.0, 0, 0.1]])
        >>> targets = torch.tensor([[[0.0, 0.01, 0.2], [0.15, 0, 0.1]]])  # a lift, a carry
        >>> tcp_frame_cost(targets, tcp, torch.tensor([True])).tolist()
        [[0.0, 0.20000000298023224]]
    """
    cost = torch.full(targets.shape[:-1], FRAME_PRIOR_PENALTY, dtype=targets.dtype, device=targets.device)
    if holding is None:
        return cost
    lift = (targets[..., :2] - tcp[..., None, :2]).norm(dim=-1) < LIFT_RADIUS
    return cost.masked_fill(lift & holding[..., None], 0.0)


@functools.lru_cache(maxsize=256)
def point_code(index: int, width: int) -> torch.Tensor:
    """A fixed code ``[width]`` told apart by a point's index in its set: added to the pointer
    key of that point's frame (the points share one entry, so one name token). Fixed rather
    than learned, so policies trained before point sets existed load unchanged."""
    freqs = torch.exp(-math.log(100.0) * torch.arange(width // 2) / max(1, width // 2))
    code = torch.cat([torch.sin((index + 1) * freqs), torch.cos((index + 1) * freqs)])
    return torch.nn.functional.pad(code, (0, width - len(code)))


@functools.lru_cache(maxsize=64)
def point_codes(points: tuple[int, ...], width: int) -> torch.Tensor:
    """The codes ``[F, width]`` of a layout's frames (zero for a frame outside a point set);
    cached, as a layout repeats every batch."""
    return torch.stack([point_code(j, width) if j >= 0 else torch.zeros(width) for j in points])


def refuse_cameras() -> None:
    """Key poses from camera observations need a head over image heatmaps (RVT's), not built."""
    raise NotImplementedError("the key-pose head reads its frames from state entries; camera "
                              "observations need a head over image heatmaps (not built): use "
                              "state_dict observations with policy.action=keypose")


@dataclass
class FrameLayout:
    """Where an observation's frames are: their keys, token positions and kinds."""

    keys: list[tuple[str, ...]]
    token_index: list[int]  # among the observation tokens
    full_pose: list[bool]  # 7-number pose (else a position with the world's rotation)
    num_tokens: int  # observation tokens in all
    point: list[int] | None = None  # a point set's frame: the point's index in its entry (else -1)

    def __post_init__(self):
        if self.point is None:
            self.point = [-1] * len(self.keys)


def frame_layout(observation: TensorDictBase, max_entry_dim: int) -> FrameLayout:
    """The frames of ``observation`` in the order :class:`StateDictTokenizer` makes tokens."""
    obs = observation.exclude(*IMAGE_GROUPS)
    if len(obs.keys()) != len(observation.keys()):
        refuse_cameras()
    keys, index, full, point, pos = [], [], [], [], 0
    for key in sorted(obs.keys(include_nested=True, leaves_only=True)):
        key = (key,) if isinstance(key, str) else tuple(key)
        value = obs.get(key)
        numel = value.reshape(*value.shape[: obs.batch_dims], -1).shape[-1]
        if is_frame_entry(key, numel):
            keys.append(key)
            index.append(pos)
            full.append(numel == 7)
            point.append(-1)
        elif is_point_set(key, numel):
            for j in range(numel // 3):
                keys.append(key)
                index.append(pos)
                full.append(False)
                point.append(j)
        pos += len(token_names(key, numel, max_entry_dim))
    return FrameLayout(keys, index, full, pos, point)


def _frame_poses(observation: TensorDictBase, layout: FrameLayout) -> torch.Tensor:
    """``[*B, F, 7]`` world poses of the frames (a position gets the identity rotation)."""
    poses = []
    for key, full, j in zip(layout.keys, layout.full_pose, layout.point):
        value = observation.get(key).float()
        if j >= 0:
            value = value[..., 3 * j : 3 * j + 3]
        if not full:
            value = torch.cat([value, value.new_tensor([1.0, 0, 0, 0]).expand(*value.shape[:-1], 4)], -1)
        else:
            value = torch.cat([value[..., :3], standardize(value[..., 3:])], -1)
        poses.append(value)
    return torch.stack(poses, -2)


def toward_pairs(layout: FrameLayout) -> list[tuple[int, int]]:
    """``(i, j)`` for every ordered pair of object or goal frames of ``layout`` (not the tcp,
    not a point of a point set): the toward frames' origins and what each faces."""
    objects = [i for i, (key, j) in enumerate(zip(layout.keys, layout.point)) if key != TCP_FRAME and j < 0]
    return [(i, j) for i in objects for j in objects if i != j]


def toward_poses(poses: torch.Tensor, pairs: list[tuple[int, int]]) -> torch.Tensor:
    """``[*B, T, 7]``: for each pair ``(i, j)`` of frames ``poses [*B, F, 7]``, ``i``'s position
    turned about the world's vertical to face ``j`` (its x axis along ``j - i`` in the table's
    plane; the world's axes where ``j`` lies straight above or below ``i``).

    Example:
        >>> poses = torch.tensor([[0.0, 0, 0, 1, 0, 0, 0], [0.0, 1, 0, 1, 0, 0, 0]])
        >>> toward_poses(poses, [(0, 1)])[0, 3:].tolist()  # a quarter turn: x toward +y
        [0.7071067690849304, 0.0, 0.0, 0.7071067690849304]
    """
    if not pairs:
        return poses.new_zeros(*poses.shape[:-2], 0, 7)
    i = torch.tensor([a for a, _ in pairs], device=poses.device)
    j = torch.tensor([b for _, b in pairs], device=poses.device)
    d = poses[..., j, :2] - poses[..., i, :2]
    yaw = torch.atan2(d[..., 1], d[..., 0])  # atan2(0, 0) = 0: the world's axes
    zero = torch.zeros_like(yaw)
    quat = torch.stack([torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)], -1)
    return torch.cat([poses[..., i, :3], quat], -1)


class KeyPoseHead(ChunkHead):
    """Next ``horizon`` key poses ``[*B, K, 8]`` (position, quaternion wxyz, gripper) from the
    MVTE's features and the observation's frames (see module docstring).

    Args:
        width: token width C.
        horizon: K, key poses predicted per query (SAM-E predicts 5; the executor reaches
            the first and queries again).
        max_entry_dim: the state tokenizer's, to locate each frame's token.
        prototypes: M, learned offset templates the head chooses among.
        hidden: width of the pooled-feature MLP.
        anchors: let the head move an object's frame rather than the tcp: ``True`` any
            object's, ``"held"`` only an object the fingers hold (closed on something, not on
            nothing, and the object's frame within ``HOLD_RADIUS`` of the tcp), ``"holding"``
            the held object whenever there is one (the tcp is then no candidate, and templates
            seeded from such a key pose are the held object's target, not the tcp's: the
            target then follows the object as it now sits in the hand, a closed loop on it at
            key-pose rate), ``False`` never.
        min_move: ``(metres, radians)``: at inference, a candidate of the first key pose this
            close to the current tcp pose is passed over (``None``: never).
        templates: which templates are candidates: ``"seeded"`` only
            those seeded from demos so far (``template_used``), ``"all"`` every prototype,
            the unseeded ones at their random start too.
        held_frames: ``False`` takes the object in the fingers (the nearest held one) out
            of the reference frames while it is held: it moves with the tcp, so a key pose
            aimed by it repeats how the object hung in the demo (a peg that pivots in the
            hand swings differently under the executor than under the planner) rather than
            where the tcp should go. The held object may still be the anchor.
        toward_frames: ``True`` adds, for every ordered pair of object or goal entries
            ``(i, j)``, a frame at ``i`` turned about the vertical to face ``j`` (RollBall's
            strike runs from the ball toward the goal, whatever the world's axes). Its key is
            parameter-free (``i``'s key plus ``j``'s, half-turned), so a policy trained
            without these frames loads and can learn to choose them in a later session.
            ``"sessions"``: only there, the base session without them
            (:func:`set_session_frames` switches them; ``toward_frames`` then says whether
            they are on now).
    """

    def __init__(self, width: int, horizon: int = 1, max_entry_dim: int = 32, prototypes: int = 64,
                 hidden: int = 256, anchors: bool | str = "held",
                 min_move: tuple[float, float] | None = (0.005, 0.05), templates: str = "seeded",
                 held_frames: bool = False, toward_frames: bool | str = False):
        super().__init__(width, horizon, KEYPOSE_DIM)
        if toward_frames not in TOWARD or not isinstance(toward_frames, (bool, str)):
            raise ValueError(f"toward_frames must be one of {TOWARD}, got {toward_frames!r}")
        if not (isinstance(anchors, bool) or anchors in ANCHORS):
            raise ValueError(f"anchors must be one of (True, False, {', '.join(map(repr, ANCHORS))}), got {anchors!r}")
        if templates not in TEMPLATES:
            raise ValueError(f"templates must be one of {TEMPLATES}, got {templates!r}")
        self.templates, self.held_frames = templates, held_frames
        self.toward_setting, self.toward_frames = toward_frames, toward_frames is True
        self.max_entry_dim, self.prototypes, self.anchors = max_entry_dim, prototypes, anchors
        self.min_move = min_move
        k = horizon
        self.trunk = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, hidden), nn.GELU())
        # per key pose: frame query, anchor query, template logits
        self.frame_query = nn.Linear(hidden, k * width)
        self.anchor_query = nn.Linear(hidden, k * width)
        self.proto_logits = nn.Linear(hidden, k * prototypes)
        self.frame_key = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width))
        self.anchor_key = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width))
        self.world_key = nn.Parameter(torch.randn(width) * 0.02)
        self.aligned_key = nn.Parameter(torch.randn(width) * 0.02)
        self.tcp_anchor_key = nn.Parameter(torch.randn(width) * 0.02)
        self.proto_pos = nn.Parameter(torch.randn(prototypes, 3) * 0.05)
        identity6 = torch.tensor([1.0, 0, 0, 0, 1, 0])
        self.proto_rot = nn.Parameter(identity6 + torch.randn(prototypes, 6) * 0.1)
        self.proto_gripper = nn.Parameter(torch.zeros(prototypes))  # each template's gripper logit
        # each template's own frame query, added to the features' (zero: the same frame choice
        # for every template, as a head saved before 2026-12-24 chose)
        self.template_frame = nn.Parameter(torch.zeros(prototypes, width))
        # templates seeded from demos so far; the others are free for later sessions' key poses
        self.register_buffer("template_used", torch.zeros(prototypes, dtype=torch.bool))
        # the command a template sends when it closes the gripper: the demos' own (ManiSkill's
        # LiftPegUpright planner closes at -0.6, a looser grip that lets the peg pivot upright)
        self.register_buffer("proto_closed", torch.full((prototypes,), -1.0))
        # which reference frames each template may use (ANY_AXES, TCP_AXES, OBJECT_AXES): a
        # template seeded in the tcp's own axes ("open where you are") applied in the cube's
        # own axes at the same place would turn the gripper to the cube's orientation
        self.register_buffer("template_axes", torch.full((prototypes,), ANY_AXES, dtype=torch.long))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a head saved before 2026-12-21 also holds the mixed offsets' gripper layer, unused
        # with chosen templates: its policies load as they acted
        for name in ("gripper.weight", "gripper.bias"):
            state_dict.pop(prefix + name, None)
        # ... and one saved before templates kept their closed command closed at -1
        state_dict.setdefault(prefix + "proto_closed", torch.full((self.prototypes,), -1.0))
        # ... and one saved before the frame choice was conditioned on the template
        state_dict.setdefault(prefix + "template_frame", torch.zeros_like(self.template_frame.detach()))
        # ... and one saved before templates seeded in a frame's own axes kept to that kind of frame
        state_dict.setdefault(prefix + "template_axes", torch.full((self.prototypes,), ANY_AXES, dtype=torch.long))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @torch.no_grad()
    def fit_action_normalization(self, actions: torch.Tensor, min_std: float = 1e-2) -> None:
        """Nothing to normalise: key poses are metres and rotations in the observation's frames."""

    @torch.no_grad()
    def fit_targets(self, parts: list[TensorDictBase], names: list[str] | None = None) -> None:
        """Start templates where the demos' key poses are (``parts``: training samples with
        ``observation`` and ``action_chunk [N, K, 8]``, one TensorDict per task): whole
        templates, a key pose's offset from its nearest object or goal position with its
        rotation and gripper, so every phase of the demos has a template from the first step
        (the mixture of experts otherwise lets one template take several phases; a rotation
        loss has no gradient half a turn away, so a template must not start at the identity
        when the gripper points down). Called again in a later session, it seeds free
        templates for the new tasks' key poses that the seeded ones do not cover, and leaves
        the others as they are. Deterministic. Where the session's share of free templates
        runs out before a task (``names``: one per part) has one per key frame of its demos, a
        warning names the tasks left short and ``policy.keypose_prototypes``: a key pose with
        no template of its own is reached only as well as another phase's template fits it."""
        self._seed_templates(parts, names=names)

    @torch.no_grad()
    def _seed_templates(self, parts: list[TensorDictBase], tolerance: float = 1.0,
                        names: list[str] | None = None) -> list[int]:
        """Seed free templates at the key poses of ``parts`` that no seeded template covers
        (``keypose_errors`` above ``tolerance``: 1 = 1 cm or about 0.5 rad; or the other
        gripper command), each at the uncovered key pose that covers the most others of its
        part, the parts taking turns (one part per task: a task whose demos have many
        distinct key poses does not take the slots of the others) and each seeding at most
        as many as one of its demos has key frames, using at most half the free templates
        (later sessions keep the rest).
        Deterministic; returns the templates seeded."""
        offsets, masks, grips, owner, demo, budget = [], [], [], [], [], {}
        for part, td in enumerate(parts):
            targets = td["action_chunk"].reshape(-1, td["action_chunk"].shape[-1]).float()
            layout = frame_layout(td["observation"], self.max_entry_dim)
            if not [key for key in layout.keys if key != TCP_FRAME]:
                continue
            k = td["action_chunk"].shape[-2]
            if self.anchors == "holding":  # a key pose sent holding something is the object's target
                targets = self._held_targets(td["observation"], layout, targets.reshape(-1, k, targets.shape[-1]))
                targets = targets.reshape(-1, targets.shape[-1])
            poses = _frame_poses(td["observation"], layout)  # [N, F, 7]
            # the nearest frame, the tcp farther by ``tcp_frame_cost`` (the object shift's
            # rule too, so that a template is seeded in the frame its target moves with in
            # training); with ``held_frames=False`` the object in the fingers is none
            cost = poses.new_zeros(poses.shape[0], k, poses.shape[1])
            if TCP_FRAME in layout.keys:
                tcp_i = layout.keys.index(TCP_FRAME)
                qpos = td["observation"].get(QPOS) if QPOS in td["observation"].keys(include_nested=True) else None
                held = self._held_reference(poses, layout, tcp_i, qpos)
                holding = None
                if held is not None:
                    held = held[:, 1 : 1 + len(layout.keys)]
                    holding = held.any(-1)
                    cost = cost.masked_fill(held.unsqueeze(1), float("inf"))
                cost[..., tcp_i] = tcp_frame_cost(targets.view(-1, k, targets.shape[-1])[..., :3],
                                                  poses[:, tcp_i, :3], holding)
            per_key = poses.unsqueeze(1).expand(-1, k, -1, -1).reshape(-1, len(layout.keys), 7)  # [N*K, F, 7]
            frames = per_key[..., :3]
            cost = cost.reshape(-1, len(layout.keys))
            rel = targets[:, None, :3] - frames  # [N*K, F, 3]: offsets with the world's axes
            nearest = (rel.norm(dim=-1) + cost).argmin(-1)
            seeds = torch.cat([rel[torch.arange(len(rel)), nearest], targets[:, 3:7]], -1)[:, None]
            valid = torch.ones(seeds.shape[:2], dtype=torch.bool, device=seeds.device)
            # column 1: the offset in the nearest object's own axes, where that is a full pose
            # (a grasp that turns with the peg's yaw, an insertion that turns with the box's);
            # column 2: in the tcp's own axes, for a key pose whose nearest frame is the tcp (a
            # lift of what it holds) or one at the tcp ("open where you are"), whatever is
            # nearest; not for every key pose: "29 cm up from the tcp" then also covers a lift
            # nearest the peg, is reached and chosen again (LiftPegUpright 0.92 -> 0.00)
            own = pose_mul(pose_inv(per_key[torch.arange(len(rel)), nearest]), targets[:, :7])
            full_near = torch.tensor(layout.full_pose, device=seeds.device)[nearest]
            if TCP_FRAME in layout.keys:
                full_near = full_near & (nearest != tcp_i)
                by_tcp = pose_mul(pose_inv(per_key[:, tcp_i]), targets[:, :7])
                has_tcp = (by_tcp[:, :3].norm(dim=-1) <= TCP_AXES_RADIUS) | (nearest == tcp_i)
            else:
                by_tcp, has_tcp = own, torch.zeros_like(full_near)
            seeds = torch.cat([seeds, own[:, None], by_tcp[:, None]], 1)
            valid = torch.cat([valid, full_near[:, None], has_tcp[:, None]], 1)
            if self.toward_frames:
                more, ok = self._toward_seeds(poses, layout, nearest, cost, targets[:, :7], k)
                seeds, valid = torch.cat([seeds, more], 1), torch.cat([valid, ok], 1)
            offsets.append(seeds)
            masks.append(valid)
            grips.append(targets[:, 7])
            owner.append(torch.full((len(rel),), part))
            # samples that do not say which demo they are from count as a demo each
            episode = td["episode"].reshape(-1) if "episode" in td.keys() else torch.arange(td.numel())
            demo.append(episode.repeat_interleave(k) * len(parts) + part)  # per key pose, unique across parts
            budget[part] = keyframes_per_demo(td)
        if not offsets:
            return []
        # each key pose's seeds: its offset from its nearest frame with the world's axes (column
        # 0), in that frame's own axes (column 1, an object's full pose only), in the tcp's own
        # axes (column 2), then (toward_frames) from each toward frame there. A template covers
        # a key pose through the kind of frame it was seeded in (``template_axes``): one seeded
        # in the world's axes (or in a toward frame, or seeded before its kind was kept) through
        # column 0, one seeded in an object's own axes through column 1, in the tcp's through
        # column 2, one seeded in a toward frame also through any toward frame. Any frame
        # at all would let a template cover one demo's key pose by chance (a grasp whose yaw
        # happens to lie within the tolerance of a base template's in the frame facing the
        # other cube), which the object shift then breaks in training, and no template is left
        # for that key pose.
        width = max(o.shape[1] for o in offsets)
        masks = torch.cat([torch.cat([m, m.new_zeros(len(m), width - m.shape[1])], 1) for m in masks])  # [M, V]
        offsets = torch.cat([torch.cat([o, o[:, :1].expand(-1, width - o.shape[1], -1)], 1) for o in offsets])
        grips, owner, demo = torch.cat(grips), torch.cat(owner), torch.cat(demo)
        column_kind = torch.full((width,), TOWARD_KIND, dtype=torch.long, device=masks.device)
        column_kind[0], column_kind[1], column_kind[2] = WORLD_KIND, OWN_KIND, TCP_KIND
        templates = torch.cat([self.proto_pos, matrix_to_quat(rotation_6d_to_matrix(self.proto_rot))], -1)
        used = self.template_used.nonzero().flatten().tolist()
        free = (~self.template_used).nonzero().flatten().tolist()
        opens = grips > 0

        def errors(poses, opening, to, to_opening):  # a template with the other gripper does not cover
            return keypose_errors(poses, to) + 1e3 * (opening != to_opening)

        def fit(poses, opening, idx, kinds):  # [T, len(idx)]: each template's error on key poses
            # idx through its kind of frame (``kinds [T]``), its best seed there
            err = errors(poses[:, None, None], opening[:, None, None], offsets[idx][None], opens[idx][None, :, None])
            kind = column_kind[None] == kinds[:, None]  # [T, V]
            return err.masked_fill(~(masks[idx][None] & kind[:, None]), float("inf")).min(-1).values

        everything = torch.arange(len(offsets), device=offsets.device)
        gap = torch.full((len(offsets),), float("inf"))
        if used:  # how far each key pose is from the templates it could use
            used_kinds = torch.tensor(KIND_OF_AXES, device=masks.device)[self.template_axes[used].to(masks.device)]
            gap = fit(templates[used], self.proto_gripper[used] > 0, everything, used_kinds).min(0).values
        seeded, turn, count = [], 0, dict.fromkeys(budget, 0)
        share = free[: max(1, len(free) // 2)]

        def open_parts():  # tasks with key poses no template covers and budget left
            # a task seeds at most one template per key frame of its demos: a task whose key
            # poses vary beyond the tolerance (a grasp turning with the cube's yaw) would
            # otherwise take a template for each variant and leave none for the others
            return [p for p in owner[gap > tolerance].unique().tolist() if count[p] < budget[p]]

        for slot in share:
            waiting = open_parts()
            if not waiting:
                break
            part = min((p for p in waiting if p >= turn), default=waiting[0])
            turn = part + 1
            # the uncovered key pose that covers the most others of its task (a phase's
            # centre, not its outlier: the budget is one template per phase), on at most
            # COVER_SAMPLES of them, evenly spaced. A key pose's seed in its frame's own axes
            # or in a toward frame is a candidate only where it covers more demos than its seed
            # in the world's axes: one demo fits all, and one demo's several samples must not
            # outvote the world's axes
            cand = ((owner == part) & (gap > tolerance)).nonzero().flatten()
            cand = cand[:: max(1, math.ceil(len(cand) * width / COVER_SAMPLES))]
            seeds = offsets[cand].reshape(-1, 7)  # [C * V, 7]: every seed of every candidate
            kinds = column_kind.repeat(len(cand))  # [C * V]: the seed's kind of frame
            covered = fit(seeds, opens[cand].repeat_interleave(width), cand, kinds) <= tolerance  # [C * V, C]
            which = torch.unique(demo[cand], return_inverse=True)[1]  # [C]: each candidate's demo
            demos = (covered.float() @ torch.nn.functional.one_hot(which).float() > 0).sum(-1).view(-1, width)
            # a toward seed on the line through its two objects competes too, and wins a tie:
            # one demo cannot tell the world's axes from the line's, and a key pose that lies
            # on the line by chance is unlikely (RollBall's run-up and strike)
            aligned = (kinds == TOWARD_KIND) & (seeds[:, 1].abs() <= TOWARD_ALIGNED * seeds[:, 0].abs())
            eligible = masks[cand].reshape(-1) & ((kinds == WORLD_KIND) | aligned | (demos > demos[:, :1]).reshape(-1))
            best = int((covered.sum(-1) + 0.5 * aligned).masked_fill(~eligible, -1).argmax())
            i, seed = int(cand[best // width]), offsets[cand[best // width], best % width]
            self.proto_pos[slot] = seed[:3]
            self.proto_rot[slot] = matrix_to_rotation_6d(quat_to_matrix(standardize(seed[3:])))
            self.proto_gripper[slot] = 2.0 if grips[i] > 0 else -2.0
            self.proto_closed[slot] = grips[i] if grips[i] <= 0 else -1.0
            self.template_used[slot] = True
            self.template_axes[slot] = AXES_OF_KIND[int(kinds[best])]
            seeded.append(slot)
            count[part] += 1
            gap = torch.minimum(gap, fit(seed[None], opens[i][None], everything, kinds[best : best + 1])[0])
        short = open_parts()
        if short:
            label = (lambda p: names[p]) if names is not None else (lambda p: f"part {p}")
            wanted = {p: f"{budget[p]:.0f}" if math.isfinite(budget[p]) else "more" for p in short}
            tasks = ", ".join(f"{label(p)} {count[p]} of {wanted[p]}" for p in short)
            warnings.warn(
                f"KeyPoseHead: this session's share of the free templates ({len(share)} of "
                f"{self.prototypes}) ran out before every task had one per key frame of its demos "
                f"({tasks}); those tasks' other key poses can only take another phase's template. "
                "Raise policy.keypose_prototypes (a session seeds at most half the free ones).",
                stacklevel=3)
        return seeded

    def _toward_seeds(self, poses: torch.Tensor, layout: FrameLayout, nearest: torch.Tensor,
                      cost: torch.Tensor, targets: torch.Tensor, k: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each key pose ``targets [N*K, 7]`` as an offset in every toward frame at its nearest
        frame (``nearest [N*K]``; ``poses [N, F, 7]``): ``[N*K, V, 7]`` and which are seeds at
        all ``[N*K, V]`` (not where the nearest frame is the tcp, the faced one is held:
        ``cost`` inf, or the key pose lies within ``TOWARD_MIN_OFFSET`` of the frame's
        vertical axis)."""
        pairs, device = toward_pairs(layout), targets.device
        if not pairs:
            return targets.new_zeros(len(targets), 0, 7), torch.zeros(len(targets), 0, dtype=torch.bool, device=device)
        origins = sorted({a for a, _ in pairs})
        per = len(pairs) // len(origins)  # every origin faces each other object once, in order
        frames = toward_poses(poses, pairs).unsqueeze(1).expand(-1, k, -1, -1).reshape(-1, len(pairs), 7)
        block = torch.full((len(layout.keys),), -1, dtype=torch.long, device=device)
        block[origins] = torch.arange(len(origins), device=device)
        which = block[nearest].clamp_min(0)[:, None] * per + torch.arange(per, device=device)  # [N*K, V]
        rows = torch.arange(len(targets), device=device)[:, None]
        local = pose_mul(pose_inv(frames[rows, which]), targets[:, None].expand(-1, per, -1))
        faced = torch.tensor([b for _, b in pairs], device=device)[which]
        ok = (block[nearest] >= 0)[:, None] & torch.isfinite(cost[rows, faced])
        # a key pose at the frame's origin (a grasp) has no displacement for the direction to
        # explain, only a rotation, and that is the object's own or the world's: a toward
        # frame would turn a grasp with the other cube's direction, not with the cube's yaw
        ok = ok & (local[..., :2].norm(dim=-1) >= TOWARD_MIN_OFFSET)
        return local, ok

    @staticmethod
    def _held_targets(observation: TensorDictBase, layout: FrameLayout, targets: torch.Tensor) -> torch.Tensor:
        """``targets [N, K, 8]`` with each tcp target of a sample whose fingers hold an object
        (the nearest held full-pose frame) replaced by where it puts that object, as the object
        now sits in the hand: ``target * tcp^-1 * object``."""
        if TCP_FRAME not in layout.keys:
            return targets
        poses = _frame_poses(observation, layout)  # [N, F, 7]
        tcp_i = layout.keys.index(TCP_FRAME)
        obj = [i for i, full in enumerate(layout.full_pose) if full and i != tcp_i and holdable(layout.keys[i][-1])]
        qpos = observation.get(QPOS) if QPOS in observation.keys(include_nested=True) else None
        if not obj or qpos is None:
            return targets
        tcp = poses[:, tcp_i]
        held, nearest = nearest_held(poses[:, obj, :3], tcp[:, :3], qpos)  # [N], [N]
        nearest = poses[:, obj][torch.arange(len(poses)), nearest]  # [N, 7]
        in_hand = pose_mul(pose_inv(tcp), nearest)[:, None].expand(-1, targets.shape[1], -1)
        moved = pose_mul(targets[..., :7], in_hand)
        out = targets.clone()
        out[..., :7] = torch.where(held[:, None, None], moved, targets[..., :7])
        return out

    def _held_reference(self, frames: torch.Tensor, layout: FrameLayout, tcp_i: int | None,
                        qpos: torch.Tensor | None, pairs: list[tuple[int, int]] = ()
                        ) -> torch.Tensor | None:
        """``[*B, F1]``: the reference frames (among world, frames, aligned, then the toward
        frames of ``pairs``) of the object in the fingers
        (:func:`~topic_rl.poses.nearest_held`): its own pose, its position with the world's
        axes and every toward frame from or to it; ``None`` where nothing can be held or
        ``held_frames`` allows them."""
        if self.held_frames or qpos is None or tcp_i is None:
            return None
        full = [i for i, f in enumerate(layout.full_pose) if f]
        objects = [i for i in full if i != tcp_i and holdable(layout.keys[i][-1])]
        if not objects:
            return None
        held, which = nearest_held(frames[..., objects, :3], frames[..., tcp_i, :3], qpos)  # [*B]
        device = frames.device  # the policy's (a GPU's where it runs on one)
        held_pos = frames[..., objects, :3].gather(
            -2, which[..., None, None].expand(*which.shape, 1, 3))  # [*B, 1, 3]
        # every entry at the held object's position is that object under another name
        # (ManiSkill's PokeCube-v1 reports the peg's position as ``goal_pos``): the tcp aside
        same = (frames[..., :3] - held_pos).norm(dim=-1) < SAME_BODY_RADIUS  # [*B, F]
        same[..., tcp_i] = False
        same.scatter_(-1, torch.tensor(objects, device=device)[which].unsqueeze(-1), True)
        aligned = same[..., full]
        mask = torch.cat([torch.zeros_like(same[..., :1]), same, aligned], -1)
        if pairs:
            mask = torch.cat([mask, same[..., [a for a, _ in pairs]] | same[..., [b for _, b in pairs]]], -1)
        return mask & held.unsqueeze(-1)

    def _template_axes_mask(self, layout: FrameLayout, num_ref: int) -> torch.Tensor:
        """``[P, F1]``: the reference frames (world, frames, aligned, toward) each template
        may use: every one, the tcp's own pose only, or an object's own pose only
        (``template_axes``)."""
        choices = [[True] * num_ref, [False] * num_ref, [False] * num_ref]  # by ANY/TCP/OBJECT_AXES
        for i, (key, full) in enumerate(zip(layout.keys, layout.full_pose)):
            if full:
                choices[TCP_AXES if key == TCP_FRAME else OBJECT_AXES][1 + i] = True
        return torch.tensor(choices, device=self.template_axes.device)[self.template_axes]

    def distribution(self, features: torch.Tensor, mask: torch.Tensor, observation: TensorDictBase,
                     names: torch.Tensor | None = None) -> dict:
        """Everything the loss and the prediction need: per (anchor, frame, offset) candidate
        tcp targets ``[*B, K, A, F, P, 7]``, the log-probabilities of each choice (the
        frame's given the template, ``frame_logp [*B, K, F, P]``), the
        templates' gripper logits ``[P]``, the frame poses ``[*B, F, 7]`` and the
        current tcp pose ``[*B, 7]``."""
        layout = frame_layout(observation, self.max_entry_dim)
        frames = _frame_poses(observation, layout) if layout.keys else features.new_zeros(
            *features.shape[:-2], 0, 7)
        lang = features.shape[-2] - layout.num_tokens
        # a frame's key is what the entry is (its name token), not where it is: the choice of
        # frame then cannot follow the positions' values (the encoder features would)
        source = features[..., lang:, :] if names is None else names
        tokens = source[..., layout.token_index, :]  # [*B, F, C]
        batch, k, c = features.shape[:-2], self.horizon, features.shape[-1]
        h = self.trunk(self.pooled(features, mask))

        # reference frames: the world, every observed frame, and each full pose's position
        # with the world's axes (a cube's yaw then does not turn a push or a place offset)
        world = frames.new_tensor([0.0, 0, 0, 1, 0, 0, 0]).expand(*batch, 1, 7)
        full = [i for i, f in enumerate(layout.full_pose) if f]
        aligned = torch.cat([frames[..., full, :3], world[..., 3:].expand(*batch, len(full), 4)], -1)
        ref = torch.cat([world, frames, aligned], -2)  # [*B, F1, 7]
        frame_keys = self.frame_key(tokens)
        if any(j >= 0 for j in layout.point):  # a point set's frames share its name token
            frame_keys = frame_keys + point_codes(tuple(layout.point), c).to(frame_keys)
        keys = torch.cat([self.world_key.expand(*batch, 1, c), frame_keys,
                          frame_keys[..., full, :] + self.aligned_key], -2)
        pairs = toward_pairs(layout) if self.toward_frames else []
        if pairs:  # frames facing another object or goal, keyed by both entries
            ref = torch.cat([ref, toward_poses(frames, pairs)], -2)
            keys = torch.cat([keys, frame_keys[..., [a for a, _ in pairs], :]
                              + frame_keys[..., [b for _, b in pairs], :].roll(c // 2, -1)], -2)
        query = self.frame_query(h).reshape(*batch, k, c)
        # the frame given the template: the features' query plus the template's own
        frame_logits = (query @ keys.transpose(-1, -2)).unsqueeze(-2)  # [*B, K, 1, F1]
        frame_logits = (frame_logits + (self.template_frame @ keys.transpose(-1, -2)).unsqueeze(-3)) / math.sqrt(c)
        tcp_i = layout.keys.index(TCP_FRAME) if TCP_FRAME in layout.keys else None
        qpos = observation.get(QPOS) if QPOS in observation.keys(include_nested=True) else None
        held_ref = self._held_reference(frames, layout, tcp_i, qpos, pairs)
        if held_ref is not None:  # the object in the hand moves with the tcp: no frame to aim by
            frame_logits = frame_logits.masked_fill(held_ref[..., None, None, :], -1e9)
        axes = self._template_axes_mask(layout, ref.shape[-2])  # [P, F1]
        frame_logits = frame_logits.masked_fill(~axes, -1e9)
        # a template none of whose frames is there (or all held) is no candidate at all
        frame_logp = torch.log_softmax(frame_logits, -1).masked_fill(frame_logits <= -1e9, -1e9)
        frame_logp = frame_logp.transpose(-1, -2)  # [*B, K, F1, P]: log p(frame | template)

        # anchors: the tcp itself, then (optionally) every full-pose object frame
        obj = [i for i, (key, full) in enumerate(zip(layout.keys, layout.full_pose))
               if full and i != tcp_i and holdable(key[-1])] if self.anchors and tcp_i is not None else []
        tcp = frames[..., tcp_i, :] if tcp_i is not None else world[..., 0, :]
        in_hand = [frames.new_tensor([0.0, 0, 0, 1, 0, 0, 0]).expand(*batch, 7)]
        in_hand += [pose_mul(pose_inv(frames[..., i, :]), tcp) for i in obj]
        in_hand = torch.stack(in_hand, -2)  # [*B, A, 7]: A^-1 * tcp
        a_keys = [self.tcp_anchor_key.expand(*batch, 1, c)]
        if obj:
            a_keys.append(self.anchor_key(tokens[..., obj, :]))
        a_keys = torch.cat(a_keys, -2)
        a_query = self.anchor_query(h).reshape(*batch, k, c)
        a_logits = a_query @ a_keys.transpose(-1, -2) / math.sqrt(c)  # [*B, K, A]
        tcp_allowed = a_logits.new_ones(batch, dtype=torch.bool)
        if obj and self.anchors in ANCHORS:
            # an object can be moved by moving the tcp only while the fingers hold it: a
            # policy that may anchor on a cube it has not grasped explains "stay where you
            # are" by the cube's frame and then moves the tcp as if it held the cube
            held = held_objects(frames[..., obj, :3], tcp[..., :3], qpos)  # [*B, A - 1]
            if self.anchors == "holding" and qpos is not None:  # something held: it is what moves
                tcp_allowed = ~held.any(-1)
            held = torch.cat([tcp_allowed.unsqueeze(-1), held], -1)
            a_logits = a_logits.masked_fill(~held.unsqueeze(-2), -1e9)
        anchor_logp = torch.log_softmax(a_logits, -1)

        proto_logits = self.proto_logits(h).reshape(*batch, k, self.prototypes)
        offset = torch.cat([self.proto_pos, matrix_to_quat(rotation_6d_to_matrix(self.proto_rot))], -1)  # [P, 7]
        if self.templates == "seeded" and self.template_used.any():
            # an unseeded template is no phase of any demo: left a candidate, it starts at the
            # identity rotation, is trained as a spare expert by the base session (which a
            # later session's seeding then overwrites) and is picked with a frame that fits
            # another template
            proto_logits = proto_logits.masked_fill(~self.template_used, -1e9)
        offset_logp = torch.log_softmax(proto_logits, -1)  # [*B, K, P]
        # F * O for every (frame, template), the same for each of the K key poses
        anchor_target = pose_mul(ref[..., :, None, :], offset).unsqueeze(-4)  # [*B, 1, F1, P, 7]

        # tcp* = F * O * (A^-1 * tcp) for every (anchor, frame, offset)
        cand = pose_mul(anchor_target.unsqueeze(-4), in_hand[..., None, :, None, None, :])  # [*B, K, A, F1, P, 7]
        return {"candidates": cand, "frame_logp": frame_logp, "anchor_logp": anchor_logp,
                "offset_logp": offset_logp, "tcp": tcp, "gripper_logit": self.proto_gripper,
                "tcp_allowed": tcp_allowed,
                "gripper_open": None if qpos is None else qpos[..., -2:].sum(-1) > OPEN_WIDTH,
                "frames": ref, "anchor_target": anchor_target,
                # indices among ref (the world is 0): the tcp's frames, and the frames that turn with an object
                "tcp_frames": [] if tcp_i is None else [1 + tcp_i, 1 + len(layout.keys) + full.index(tcp_i)],
                "rotating_frames": [1 + i for i in full]
                + list(range(1 + len(layout.keys) + len(full), ref.shape[-2]))}

    def predict(self, dist: dict) -> torch.Tensor:
        """The most likely (anchor, frame, offset) candidate, and the gripper (open: +1;
        closed: the template's demo command, ``proto_closed``):
        ``[*B, K, 8]``; the first key pose passes over candidates that would not move
        (``min_move``) while another one remains."""
        cand = joint_candidates(dist)  # [*B, K, N, 7]
        joint = joint_logp(dist).flatten(-3)  # [*B, K, N]
        logit = dist["gripper_logit"]
        if self.min_move is not None:
            dpos, dang = pose_distance(cand[..., :1, :, :], dist["tcp"][..., None, None, :])
            still = (dpos < self.min_move[0]) & (dang < self.min_move[1])  # [*B, 1, N]
            if dist.get("gripper_open") is not None:
                # a template that opens or closes the gripper where it is does move it
                opens = (logit > 0).repeat(still.shape[-1] // logit.shape[-1])  # [N]
                still = still & (opens == dist["gripper_open"][..., None, None])
            # something must remain, and a masked-out choice (an unseeded template, a frame or
            # an anchor ruled out) is nothing that could
            still = still | (joint[..., :1, :] < MASKED_LOGP)
            still = still & ~still.all(-1, keepdim=True)
            first = joint[..., :1, :].masked_fill(still, float("-inf"))
            joint = torch.cat([first, joint[..., 1:, :]], -2)
        best = joint.argmax(-1)  # [*B, K]
        pose = cand.gather(-2, best[..., None, None].expand(*best.shape, 1, 7)).squeeze(-2)
        template = best % logit.shape[-1]  # the chosen candidate's template (offsets vary fastest)
        grip = torch.where(logit[template] > 0, 1.0, self.proto_closed[template]).unsqueeze(-1)
        return torch.cat([pose, grip.to(pose.dtype)], -1)

    def forward(self, features: torch.Tensor, mask: torch.Tensor, observation: TensorDictBase,
                names: torch.Tensor | None = None) -> torch.Tensor:
        return self.predict(self.distribution(features, mask, observation, names))


def set_session_frames(policy: nn.Module, incremental: bool) -> None:
    """Switch the toward frames of every :class:`KeyPoseHead` in ``policy`` whose setting is
    ``"sessions"``: on in an incremental session (``incremental``), off in the base session.
    Call it before the session seeds its templates. Heads set to ``True`` or ``False`` keep
    theirs.

    Example:
        >>> head = KeyPoseHead(width=32, prototypes=8, toward_frames="sessions")
        >>> set_session_frames(head, incremental=True); head.toward_frames
        True
    """
    for module in policy.modules():
        if isinstance(module, KeyPoseHead) and module.toward_setting == "sessions":
            module.toward_frames = incremental


def joint_logp(dist: dict) -> torch.Tensor:
    """``[*B, K, A, F1, P]``: log-probability of each (anchor, frame, offset) candidate."""
    return (dist["anchor_logp"][..., :, None, None] + dist["frame_logp"][..., None, :, :]
            + dist["offset_logp"][..., None, None, :])


def frame_marginal(dist: dict) -> torch.Tensor:
    """``[*B, K, F1]``: each frame's probability over the templates the head would choose."""
    return (dist["frame_logp"].exp() * dist["offset_logp"].exp().unsqueeze(-2)).sum(-1)


def joint_candidates(dist: dict) -> torch.Tensor:
    """The candidates flattened over their choices: ``[*B, K, A * F1 * P, 7]``."""
    cand = dist["candidates"]
    shape = torch.broadcast_shapes(cand.shape[:-1], dist["offset_logp"].shape[:-1] + cand.shape[-4:-1])
    return cand.expand(*shape, 7).flatten(-4, -2)


def keyframes_per_demo(samples: TensorDictBase) -> int | float:
    """The most key frames one demo of ``samples`` has (``episode`` and ``keyframe``, the
    next key frame's index, per sample); ``inf`` where the samples do not say."""
    keys = samples.keys()
    if "episode" not in keys or "keyframe" not in keys or not samples.numel():
        return math.inf
    pairs = torch.unique(torch.stack([samples["episode"].reshape(-1), samples["keyframe"].reshape(-1)], -1), dim=0)
    return int(torch.unique(pairs[:, 0], return_counts=True)[1].max())


def pose_distance(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position distance (metres) and rotation angle (radians) between poses ``[..., 7]``."""
    dot = (standardize(a[..., 3:]) * standardize(b[..., 3:])).sum(-1).abs().clamp(max=1.0)
    return (a[..., :3] - b[..., :3]).norm(dim=-1), 2 * torch.acos(dot)


def keypose_errors(candidates: torch.Tensor, target: torch.Tensor, rot_weight: float = 1.0,
                   pos_unit: float = 0.01) -> torch.Tensor:
    """Error of every candidate ``[..., 7]`` against the demo's key pose ``target [..., 7]``
    (broadcast): position L1 in ``pos_unit`` (cm), plus ``rot_weight`` times the rotation
    matrices' mean absolute difference (about radians / 2 for small angles, sign-free)."""
    dpos = (candidates[..., :3] - target[..., :3]).abs().sum(-1) / pos_unit
    drot = (quat_to_matrix(candidates[..., 3:]) - quat_to_matrix(target[..., 3:])).abs().sum((-1, -2))
    return dpos + rot_weight * drot


__all__ = ["FRAME_PRIOR_PENALTY", "KEYPOSE_TEMPLATE_PARAMS", "KeyPoseHead", "frame_layout", "frame_marginal",
           "held_objects", "is_frame_entry",
           "is_point_set", "point_code",
           "joint_candidates", "joint_logp",
           "keypose_errors", "keyframes_per_demo", "pose_distance", "template_rows"]
