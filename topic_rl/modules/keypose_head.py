"""The key-pose head: encoder features -> the next ``K`` key end-effector poses, each expressed
relative to a frame the observation itself holds.

Frames are the observation's pose-valued state entries (``extra/*_pose``: object, goal, tcp
poses; ``extra/*_pos``: goal positions, with the world's rotation), plus the world frame.
Each of them has its own token in the encoder's output, so the head needs no parameter per
frame and a new task's frames (``peg_pose``, ``box_hole_pose``) are usable at once. For each
of its ``K`` key poses the head chooses:

- a **reference frame** F (pointer: a query from the pooled features against a key from each
  frame's token; a learned key for the world): an observed pose, or its position with the
  world's axes (``aligned``: a cube's yaw does not turn a push), or the world;
- an **anchor** A, the thing to move: the tcp itself, or an object frame (the object held:
  its in-hand transform ``A^-1 * tcp`` is read from the current observation, so the tcp
  target follows where the object really is in the hand);
- an **offset** O, a convex mixture of ``prototypes`` learned offsets (position and 6-D
  rotation) weighted from the pooled features.

The target is ``tcp* = F * O * (A^-1 * tcp)``, and a gripper command. The offset is a
mixture of stored values, not a function of absolute positions, so it cannot extrapolate
with them: moving the objects moves the target by the same amount (one demo generalises to
new object positions), as long as the same frame and offset are chosen.

Training (:class:`~topic_rl.objectives.keypose.KeyPoseLoss`) treats the (anchor, frame)
choice as a mixture of experts; at inference the most likely pair acts (``hard=True``).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> head = KeyPoseHead(width=32, horizon=1, max_entry_dim=32)
    >>> obs = TensorDict({"extra": {"tcp_pose": torch.randn(2, 7), "obj_pose": torch.randn(2, 7)}}, [2])
    >>> head(torch.randn(2, 5 + 2, 32), torch.ones(2, 7, dtype=torch.bool), obs).shape
    torch.Size([2, 1, 8])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from topic_rl.modules.heads import ChunkHead
from topic_rl.modules.tokenizers import IMAGE_GROUPS, token_names
from topic_rl.poses import (
    matrix_to_quat,
    matrix_to_rotation_6d,
    pose_inv,
    pose_mul,
    quat_to_matrix,
    rotation_6d_to_matrix,
    standardize,
)

TCP_FRAME = ("extra", "tcp_pose")
KEYPOSE_DIM = 8


def is_frame_entry(key: tuple[str, ...], numel: int) -> bool:
    """A pose-valued state entry: ``extra/<x>_pose`` (7 numbers) or an absolute position
    ``extra/<x>_pos`` (3 numbers; ``<a>_to_<b>_pos`` vectors are relative, not frames)."""
    if len(key) < 2 or key[0] != "extra":
        return False
    name = key[-1]
    if name.endswith("_pose") and numel == 7:
        return True
    return name.endswith("_pos") and numel == 3 and "_to_" not in name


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


def frame_layout(observation: TensorDictBase, max_entry_dim: int) -> FrameLayout:
    """The frames of ``observation`` in the order :class:`StateDictTokenizer` makes tokens."""
    obs = observation.exclude(*IMAGE_GROUPS)
    if len(obs.keys()) != len(observation.keys()):
        refuse_cameras()
    keys, index, full, pos = [], [], [], 0
    for key in sorted(obs.keys(include_nested=True, leaves_only=True)):
        key = (key,) if isinstance(key, str) else tuple(key)
        value = obs.get(key)
        numel = value.reshape(*value.shape[: obs.batch_dims], -1).shape[-1]
        if is_frame_entry(key, numel):
            keys.append(key)
            index.append(pos)
            full.append(numel == 7)
        pos += len(token_names(key, numel, max_entry_dim))
    return FrameLayout(keys, index, full, pos)


def _frame_poses(observation: TensorDictBase, layout: FrameLayout) -> torch.Tensor:
    """``[*B, F, 7]`` world poses of the frames (a position gets the identity rotation)."""
    poses = []
    for key, full in zip(layout.keys, layout.full_pose):
        value = observation.get(key).float()
        if not full:
            value = torch.cat([value, value.new_tensor([1.0, 0, 0, 0]).expand(*value.shape[:-1], 4)], -1)
        else:
            value = torch.cat([value[..., :3], standardize(value[..., 3:])], -1)
        poses.append(value)
    return torch.stack(poses, -2)


def _mix_rotations(mats: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted mean of rotation matrices ``[..., N, 3, 3]`` projected back to a rotation."""
    mean = (weights[..., None, None] * mats).sum(-3)
    return rotation_6d_to_matrix(mean[..., :2, :].flatten(-2))  # pytorch3d's 6-D: the first two rows


class KeyPoseHead(ChunkHead):
    """Next ``horizon`` key poses ``[*B, K, 8]`` (position, quaternion wxyz, gripper) from the
    MVTE's features and the observation's frames (see module docstring).

    Args:
        width: token width C.
        horizon: K, key poses predicted per query (SAM-E predicts 5; the executor reaches
            the first and queries again).
        max_entry_dim: the state tokenizer's, to locate each frame's token.
        prototypes: M, learned offsets the head mixes.
        hidden: width of the pooled-feature MLP.
        anchors: let the head move a held object's frame rather than the tcp.
        pool: ``"mean"`` | ``"attention"``, as :class:`ChunkHead`.
    """

    def __init__(self, width: int, horizon: int = 1, max_entry_dim: int = 32, prototypes: int = 64,
                 hidden: int = 256, anchors: bool = True, pool: str = "mean"):
        super().__init__(width, horizon, KEYPOSE_DIM, pool)
        self.max_entry_dim, self.prototypes, self.anchors = max_entry_dim, prototypes, anchors
        k = horizon
        self.trunk = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, hidden), nn.GELU())
        # per key pose: frame query, anchor query, prototype logits, gripper logit
        self.frame_query = nn.Linear(hidden, k * width)
        self.anchor_query = nn.Linear(hidden, k * width)
        self.proto_logits = nn.Linear(hidden, k * prototypes)
        self.gripper = nn.Linear(hidden, k)
        self.frame_key = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width))
        self.anchor_key = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width))
        self.world_key = nn.Parameter(torch.randn(width) * 0.02)
        self.aligned_key = nn.Parameter(torch.randn(width) * 0.02)
        self.tcp_anchor_key = nn.Parameter(torch.randn(width) * 0.02)
        self.proto_pos = nn.Parameter(torch.randn(prototypes, 3) * 0.05)
        identity6 = torch.tensor([1.0, 0, 0, 0, 1, 0])
        self.proto_rot = nn.Parameter(identity6 + torch.randn(prototypes, 6) * 0.1)

    @torch.no_grad()
    def fit_action_normalization(self, actions: torch.Tensor, min_std: float = 1e-2) -> None:
        """Nothing to normalise: key poses are metres and rotations in the observation's frames."""

    @torch.no_grad()
    def fit_targets(self, targets: torch.Tensor, generator: torch.Generator | None = None) -> None:
        """Start the prototype rotations at rotations the demos' key poses have
        (``targets [N, K, 8]``, world frame), drawn at random: a rotation loss has no gradient
        half a turn away from its target, so prototypes must not start at the identity when
        the gripper points down."""
        quats = targets.reshape(-1, targets.shape[-1])[:, 3:7].float()
        if not len(quats):
            return
        pick = torch.randint(len(quats), (self.prototypes,), generator=generator)
        self.proto_rot.copy_(matrix_to_rotation_6d(quat_to_matrix(standardize(quats[pick]))))

    def distribution(self, features: torch.Tensor, mask: torch.Tensor, observation: TensorDictBase,
                     names: torch.Tensor | None = None) -> dict:
        """Everything the loss and the prediction need: per (anchor, frame) candidate tcp
        targets ``[*B, K, A, F, 7]``, their log-probabilities, the gripper logits ``[*B, K]``,
        and the frame poses ``[*B, F, 7]``."""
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
        keys = torch.cat([self.world_key.expand(*batch, 1, c), frame_keys,
                          frame_keys[..., full, :] + self.aligned_key], -2)
        query = self.frame_query(h).reshape(*batch, k, c)
        frame_logp = torch.log_softmax(query @ keys.transpose(-1, -2) / math.sqrt(c), -1)  # [*B, K, F1]

        # anchors: the tcp itself, then (optionally) every full-pose object frame
        tcp_i = layout.keys.index(TCP_FRAME) if TCP_FRAME in layout.keys else None
        obj = [i for i, (key, full) in enumerate(zip(layout.keys, layout.full_pose))
               if full and i != tcp_i] if self.anchors and tcp_i is not None else []
        tcp = frames[..., tcp_i, :] if tcp_i is not None else world[..., 0, :]
        in_hand = [frames.new_tensor([0.0, 0, 0, 1, 0, 0, 0]).expand(*batch, 7)]
        in_hand += [pose_mul(pose_inv(frames[..., i, :]), tcp) for i in obj]
        in_hand = torch.stack(in_hand, -2)  # [*B, A, 7]: A^-1 * tcp
        a_keys = [self.tcp_anchor_key.expand(*batch, 1, c)]
        if obj:
            a_keys.append(self.anchor_key(tokens[..., obj, :]))
        a_keys = torch.cat(a_keys, -2)
        a_query = self.anchor_query(h).reshape(*batch, k, c)
        anchor_logp = torch.log_softmax(a_query @ a_keys.transpose(-1, -2) / math.sqrt(c), -1)  # [*B, K, A]

        # offsets: a convex mixture of prototypes
        w = torch.softmax(self.proto_logits(h).reshape(*batch, k, self.prototypes), -1)
        off_pos = w @ self.proto_pos  # [*B, K, 3]
        off_rot = _mix_rotations(rotation_6d_to_matrix(self.proto_rot), w)  # [*B, K, 3, 3]
        offset = torch.cat([off_pos, matrix_to_quat(off_rot)], -1)  # [*B, K, 7]

        # tcp* = F * O * (A^-1 * tcp) for every (anchor, frame)
        anchor_target = pose_mul(ref.unsqueeze(-3), offset.unsqueeze(-2))  # [*B, K, F1, 7]
        cand = pose_mul(anchor_target.unsqueeze(-3), in_hand[..., None, :, None, :])  # [*B, K, A, F1, 7]
        return {"candidates": cand, "frame_logp": frame_logp, "anchor_logp": anchor_logp,
                "gripper_logit": self.gripper(h), "frames": ref, "anchor_target": anchor_target,
                # indices among ref (the world is 0): the tcp's frames, and the frames that turn with an object
                "tcp_frames": [] if tcp_i is None else [1 + tcp_i, 1 + len(layout.keys) + full.index(tcp_i)],
                "rotating_frames": [1 + i for i in full]}

    def predict(self, dist: dict) -> torch.Tensor:
        """The most likely (anchor, frame) candidate, and the gripper at +-1: ``[*B, K, 8]``."""
        cand = dist["candidates"]
        joint = dist["anchor_logp"].unsqueeze(-1) + dist["frame_logp"].unsqueeze(-2)  # [*B, K, A, F1]
        best = joint.flatten(-2).argmax(-1)  # [*B, K]
        flat = cand.flatten(-3, -2)  # [*B, K, A*F1, 7]
        pose = flat.gather(-2, best[..., None, None].expand(*best.shape, 1, 7)).squeeze(-2)
        grip = torch.where(dist["gripper_logit"] > 0, 1.0, -1.0).unsqueeze(-1)
        return torch.cat([pose, grip.to(pose.dtype)], -1)

    def forward(self, features: torch.Tensor, mask: torch.Tensor, observation: TensorDictBase,
                names: torch.Tensor | None = None) -> torch.Tensor:
        return self.predict(self.distribution(features, mask, observation, names))


def keypose_errors(candidates: torch.Tensor, target: torch.Tensor, rot_weight: float = 1.0,
                   pos_unit: float = 0.01) -> torch.Tensor:
    """Error of every candidate ``[..., 7]`` against the demo's key pose ``target [..., 7]``
    (broadcast): position L1 in ``pos_unit`` (cm), plus ``rot_weight`` times the rotation
    matrices' mean absolute difference (about radians / 2 for small angles, sign-free)."""
    dpos = (candidates[..., :3] - target[..., :3]).abs().sum(-1) / pos_unit
    drot = (quat_to_matrix(candidates[..., 3:]) - quat_to_matrix(target[..., 3:])).abs().sum((-1, -2))
    return dpos + rot_weight * drot


__all__ = ["KeyPoseHead", "frame_layout", "is_frame_entry", "keypose_errors"]
