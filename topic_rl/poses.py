"""Rigid poses as tensors ``[..., 7]`` = position (3) + quaternion (4, wxyz, SAPIEN's order).

The rotation algebra is pytorch3d's, as shipped in ``pytorch_kinematics`` (a dependency of
ManiSkill): quaternions wxyz, matrices acting on column vectors. What is here composes
poses, measures their distance and interpolates between them, the few operations key frames,
the key-pose head and the key-pose executor share.

Example:
    >>> import torch
    >>> from topic_rl.poses import pose_inv, pose_mul
    >>> a = torch.tensor([0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0])  # 180 degrees about z
    >>> pose_mul(a, pose_inv(a)).round(decimals=6)
    tensor([0., 0., 0., 1., 0., 0., 0.])
"""

from __future__ import annotations

import torch
from pytorch_kinematics.transforms import rotation_conversions as rc

IDENTITY = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def identity_pose(*batch: int, like: torch.Tensor | None = None) -> torch.Tensor:
    """Identity poses ``[*batch, 7]``."""
    out = torch.tensor(IDENTITY)
    if like is not None:
        out = out.to(like)
    return out.expand(*batch, 7).clone()


def standardize(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions with a non-negative real part (q and -q are one rotation)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return rc.standardize_quaternion(q)


def pose_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a * b``: the pose ``b`` (given in ``a``'s frame) in ``a``'s parent frame."""
    p = a[..., :3] + rc.quaternion_apply(a[..., 3:], b[..., :3])
    q = rc.quaternion_multiply(a[..., 3:], b[..., 3:])
    return torch.cat([p, q], -1)


def pose_inv(a: torch.Tensor) -> torch.Tensor:
    """``a^-1``."""
    q = rc.quaternion_invert(a[..., 3:])
    return torch.cat([-rc.quaternion_apply(q, a[..., :3]), q], -1)


def quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (radians, in [0, pi]) between two rotations."""
    dot = (q1 * q2).sum(-1).abs().clamp(max=1.0)
    return 2 * torch.acos(dot)


def pose_distance(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(position distance in metres, rotation angle in radians) between poses."""
    return (a[..., :3] - b[..., :3]).norm(dim=-1), quat_angle(a[..., 3:], b[..., 3:])


def slerp(q1: torch.Tensor, q2: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Spherical linear interpolation from ``q1`` (t = 0) to ``q2`` (t = 1), the short way."""
    t = torch.as_tensor(t, dtype=q1.dtype, device=q1.device)
    dot = (q1 * q2).sum(-1, keepdim=True)
    q2 = torch.where(dot < 0, -q2, q2)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin = torch.sin(theta)
    t = t.unsqueeze(-1) if t.dim() == q1.dim() - 1 and t.dim() else t
    small = sin < 1e-6
    w1 = torch.where(small, 1 - t, torch.sin((1 - t) * theta) / sin.clamp_min(1e-12))
    w2 = torch.where(small, t, torch.sin(t * theta) / sin.clamp_min(1e-12))
    return standardize(w1 * q1 + w2 * q2)


def interpolate_pose(a: torch.Tensor, b: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """The straight-line pose from ``a`` (t = 0) to ``b`` (t = 1): linear position, slerp rotation."""
    t = torch.as_tensor(t, dtype=a.dtype, device=a.device)
    p = a[..., :3] + (b[..., :3] - a[..., :3]) * (t.unsqueeze(-1) if t.dim() else t)
    return torch.cat([p, slerp(a[..., 3:], b[..., 3:], t)], -1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    return rc.quaternion_to_matrix(q)


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    return standardize(rc.matrix_to_quaternion(m))


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Zhou et al.'s continuous 6-D rotation representation -> rotation matrix."""
    return rc.rotation_6d_to_matrix(d6)


def matrix_to_rotation_6d(m: torch.Tensor) -> torch.Tensor:
    return rc.matrix_to_rotation_6d(m)


def matrix_to_euler_xyz(m: torch.Tensor) -> torch.Tensor:
    """XYZ Euler angles, the convention of ManiSkill's end-effector pose controllers."""
    return rc.matrix_to_euler_angles(m, "XYZ")


# The Panda's fingers, read from its two finger joints (0-0.04 m each), say whether it holds something.
OPEN_WIDTH = 0.07  # the joints sum above this when open
EMPTY_WIDTH = 0.005  # ... and below this when closed on nothing (PushCube's closed pusher)
HOLD_RADIUS = 0.15  # m: a held object's frame lies this close to the tcp (a peg held at its end: 10 cm)
PANDA_QPOS = 9  # 7 arm joints and the 2 fingers; a shorter qpos is a robot without fingers (panda_stick: 7)


def holdable(name: str) -> bool:
    """Whether a pose entry named ``name`` (``extra/<name>``) can be an object in the hand: a
    goal (``goal_pose``, ``goal_pos``: where an object should go) cannot, however near the
    tcp it lies; the object brought there would otherwise be confused with it (at
    PlugCharger's and PegInsertionSideGoal's insertion, charger and peg lie at their goal).

    Example:
        >>> holdable("peg_pose"), holdable("goal_pose")
        (True, False)
    """
    return not name.startswith("goal")


def held_objects(positions: torch.Tensor, tcp: torch.Tensor, qpos: torch.Tensor | None) -> torch.Tensor:
    """``[*B, N]``: which of the objects at ``positions [*B, N, 3]`` the Panda's fingers may
    hold: closed on something (the finger joints ``qpos[..., -2:]`` sum between
    ``EMPTY_WIDTH`` and ``OPEN_WIDTH``) and within ``HOLD_RADIUS`` of the tcp. Without the
    joint state, every object counts; a robot without fingers (``qpos`` shorter than the
    Panda's ``PANDA_QPOS``: the drawing tasks' stick) holds nothing."""
    near = (positions - tcp.unsqueeze(-2)).norm(dim=-1) < HOLD_RADIUS
    if qpos is None:
        return torch.ones_like(near)
    if qpos.shape[-1] < PANDA_QPOS:  # its last two joints are the arm's, not fingers
        return torch.zeros_like(near)
    width = qpos[..., -2:].sum(-1, keepdim=True)
    return near & (width > EMPTY_WIDTH) & (width < OPEN_WIDTH)


def nearest_held(positions: torch.Tensor, tcp: torch.Tensor, qpos: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(held [*B], index [*B])``: whether the fingers hold any of the objects at
    ``positions [*B, N, 3]`` (:func:`held_objects`), and which, the one nearest the tcp
    (the executor's and the key-pose head's rule for "the object in the hand")."""
    held = held_objects(positions, tcp, qpos)
    dist = (positions - tcp.unsqueeze(-2)).norm(dim=-1).masked_fill(~held, float("inf"))
    return held.any(-1), dist.argmin(-1)
