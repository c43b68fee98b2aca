"""BC for the key-pose head: a mixture-of-experts pose loss, a nearest-frame prior, the gripper.

For each of the next ``K`` demo key poses (``action_chunk [*B, K, 8]``, padded ones masked by
``action_is_pad``) the :class:`~topic_rl.modules.keypose_head.KeyPoseHead` proposes one tcp
target per (anchor, frame) pair. The pose loss is the negative log-likelihood of a mixture
whose components are those candidates:
``-tau * log sum_afo p(a) p(f) p(o) exp(-err_afo / tau)`` (``err`` in cm plus the rotation
error and the gripper's; ``o`` the offset template), so training settles on one frame, one
anchor and one template per phase instead of averaging several, and inference takes the
most likely candidate.

With one demo every frame explains the key pose (some offset always fits), so the choice is
a prior's: ``near_weight`` charges each frame its distance (cm) from the target, the world
and tcp frames ``world_penalty`` metres more (PushCube's goals lie beside the world origin;
the tcp is always near the pose it just reached), a frame that turns with its object
``rotating_penalty`` metres more than the same position with the world's axes, and
``anchor_weight`` charges moving a held object rather than the tcp. With many demos the data
outweighs both. The gripper command is a binary cross-entropy (open > 0) of each template's
own gripper logit, inside the mixture, as part of how well a template fits the key pose.

Training batches are augmented as PerAct's are: every sample's scene (each pose-valued
entry, the tcp's too, and its key-pose targets) is shifted by one random translation of up
to ``translate`` metres per axis (z a quarter of it), so the head learns to choose frames
and offsets that do not depend on where things are; relative entries (``tcp_to_obj_pos``)
and the joint state are left as they are. With ``object_shift`` > 0 each object then moves
on its own as well (:func:`shift_objects`): one demo shows one layout of the objects, and
a phase read from how far the cube lies from the goal is a phase that the next layout
breaks.

Example:
    >>> loss = KeyPoseLoss(policy)  # doctest: +SKIP
    >>> loss(batch)["loss_bc"].backward()  # doctest: +SKIP
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.objectives import LossModule

from topic_rl.modules.keypose_head import (
    FRAME_PRIOR_PENALTY,
    QPOS,
    KeyPoseHead,
    is_frame_entry,
    is_point_set,
    joint_logp,
    keypose_errors,
    tcp_frame_cost,
)
from topic_rl.modules.policy import split_at_head
from topic_rl.poses import holdable, nearest_held

ACTION_KEY = "action_chunk"
PAD_KEY = "action_is_pad"


class KeyPoseLoss(LossModule):
    """BC loss of a policy ending in a :class:`KeyPoseHead` (see module docstring). Writes
    ``loss_bc`` (the sum of the terms, what the trainer minimises) and each term."""

    def __init__(self, policy: TensorDictSequential, *, tau: float = 1.0, rot_weight: float = 1.0,
                 near_weight: float = 0.05, world_penalty: float = FRAME_PRIOR_PENALTY, rotating_penalty: float = 0.01,
                 anchor_weight: float = 0.5, gripper_weight: float = 1.0, translate: float = 0.1,
                 object_shift: float = 0.0):
        super().__init__()
        self.front, self.head_in_keys, self.head = split_at_head(policy, KeyPoseHead, "KeyPoseLoss")
        self.tau, self.rot_weight = tau, rot_weight
        self.near_weight, self.world_penalty = near_weight, world_penalty
        self.rotating_penalty = rotating_penalty
        self.translate, self.object_shift = translate, object_shift
        self.anchor_weight, self.gripper_weight = anchor_weight, gripper_weight

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        tensordict = tensordict.clone(False)
        if self.translate > 0 and self.training:
            translate_scene(tensordict, self.translate)
        if self.object_shift > 0 and self.training:
            shift_objects(tensordict, self.object_shift)
        td = self.front(tensordict)
        dist = self.head.distribution(*(td.get(k) for k in self.head_in_keys))
        target = td.get(ACTION_KEY).float()  # [*B, K, 8]
        valid = ~td.get(PAD_KEY) if PAD_KEY in td.keys() else torch.ones(target.shape[:-1], dtype=torch.bool)
        valid = valid.to(target.dtype)
        denom = valid.sum().clamp_min(1.0)

        err = keypose_errors(dist["candidates"], target[..., None, None, None, :7], self.rot_weight)  # [*B, K, A, F1, P]
        is_open = (target[..., 7] > 0).to(target.dtype)
        # a template's gripper is part of its fit to the key pose
        logit = dist["gripper_logit"].expand(*is_open.shape, -1)  # [*B, K, P]
        grip_err = F.binary_cross_entropy_with_logits(logit, is_open[..., None].expand_as(logit), reduction="none")
        err = err + self.gripper_weight * grip_err[..., None, None, :]
        pose = -self.tau * torch.logsumexp((joint_logp(dist) - err / self.tau).flatten(-3), -1)  # [*B, K]
        loss_pose = (pose * valid).sum() / denom

        # nearest-frame prior on the frame pointer
        frames = dist["frames"]  # [*B, F1, 7], the world first
        d = (frames[..., None, :, :3] - target[..., None, :3]).norm(dim=-1) / 0.01  # [*B, K, F1]
        # the world and the tcp are no objects: the tcp is always near the pose it just reached
        d[..., 0] = d[..., 0] + self.world_penalty / 0.01
        for i in dist["tcp_frames"]:
            d[..., i] = d[..., i] + self.world_penalty / 0.01
        # between an object's pose and its position with the world's axes (one demo fits
        # both), prefer the axes that do not turn with the object
        for i in dist["rotating_frames"]:
            d[..., i] = d[..., i] + self.rotating_penalty / 0.01
        # the frame given each template, weighted by how likely the template is (not trained
        # by this prior: a template is not chosen for its frame's nearness)
        near = ((dist["frame_logp"].exp() * d.unsqueeze(-1)).sum(-2) * dist["offset_logp"].exp().detach()).sum(-1)
        loss_near = self.near_weight * (near * valid).sum() / denom
        # prefer moving the tcp over moving an object, where the tcp is a candidate at all
        tcp_p = dist["anchor_logp"][..., 0].exp()
        allowed = dist["tcp_allowed"].to(valid.dtype).unsqueeze(-1)  # [*B, 1]
        loss_anchor = self.anchor_weight * ((1 - tcp_p) * valid * allowed).sum() / denom

        # in the pose mixture above (so not added again); reported for the chosen templates
        loss_gripper = (grip_err * dist["offset_logp"].exp()).sum(-1)
        loss_gripper = self.gripper_weight * (loss_gripper * valid).sum() / denom
        total = loss_pose + loss_near + loss_anchor
        return TensorDict({"loss_bc": total, "loss_pose": loss_pose.detach(), "loss_near": loss_near.detach(),
                           "loss_anchor": loss_anchor.detach(), "loss_gripper": loss_gripper.detach()},
                          batch_size=[])


def translate_scene(td: TensorDictBase, scale: float, generator: torch.Generator | None = None) -> None:
    """Shift each sample's pose-valued observation entries and key-pose targets by one random
    translation (in place on ``td``'s entries, which are replaced, not written into)."""
    obs = td.get("observation")
    batch = obs.batch_size
    shift = (torch.rand(*batch, 3, generator=generator) * 2 - 1) * scale
    shift[..., 2] *= 0.25
    obs = obs.clone(False)
    for key in obs.keys(include_nested=True, leaves_only=True):
        key = (key,) if isinstance(key, str) else tuple(key)
        value = obs.get(key)
        numel = value.reshape(*batch, -1).shape[-1]
        if is_frame_entry(key, numel):
            obs.set(key, torch.cat([value[..., :3] + shift.to(value.dtype), value[..., 3:]], -1))
        elif is_point_set(key, numel):
            obs.set(key, (value.unflatten(-1, (-1, 3)) + shift.unsqueeze(-2).to(value.dtype)).flatten(-2))
    td.set("observation", obs)
    target = td.get(ACTION_KEY)
    td.set(ACTION_KEY, torch.cat([target[..., :3] + shift.unsqueeze(-2), target[..., 3:]], -1))


def _moved_name(moved: dict, name: str) -> str | None:
    """The moved entry a ``<a>_to_<b>_pos`` part names: itself, or the one entry it abbreviates
    (ManiSkill's ``tcp_to_verts_pos`` is to ``vertices``)."""
    if name in moved:
        return name
    stem = name.rstrip("s")
    found = [m for m in moved if m.startswith(stem)]
    return found[0] if len(found) == 1 else None


@functools.lru_cache(maxsize=64)
def _same_point_set(keys: tuple[tuple[tuple[str, ...], int], ...]) -> torch.Tensor:
    """``[E, E]``: whether two of ``keys`` (entry, point index) are points of one point set;
    cached, as the entries repeat every batch."""
    return torch.tensor([[a == b and i >= 0 for b, i in keys] for a, _ in keys])


def _turn_point_sets(pos: torch.Tensor, tcp: torch.Tensor, keys: list, generator=None) -> torch.Tensor:
    """``[*B, E, 3]``: how far each point of a point set moves when its shape turns about the
    vertical by a random angle (uniform in a full turn), pivoting on its point nearest the tcp
    (a point the tcp touches stays under it); 0 for every other entry. ManiSkill's drawing
    tasks turn their shape at random, and one demo shows one turn of it."""
    turn = torch.zeros_like(pos)
    sets: dict = {}
    for i, (key, j) in enumerate(keys):
        if j >= 0:
            sets.setdefault(key, []).append(i)
    for idx in sets.values():
        pts = pos[..., idx, :]  # [*B, n, 3]
        pivot = torch.gather(pts, -2, (pts - tcp[..., None, :]).norm(dim=-1).argmin(-1)[..., None, None]
                             .expand(*pts.shape[:-2], 1, 3))
        d = pts - pivot
        angle = (torch.rand(*pts.shape[:-2], 1, generator=generator) * 2 - 1) * math.pi
        cos, sin = angle.cos().to(d.dtype), angle.sin().to(d.dtype)
        turned = torch.stack([cos * d[..., 0] - sin * d[..., 1], sin * d[..., 0] + cos * d[..., 1], d[..., 2]], -1)
        turn[..., idx, :] = turned - d
    return turn


def shift_objects(td: TensorDictBase, scale: float, radius: float = 0.05,
                  generator: torch.Generator | None = None) -> None:
    """Move each sample's objects apart from each other: every group of frame entries (entries
    within ``radius`` of each other are one group, e.g. a goal and the receptacle it is
    defined on) gets its own random shift on the table (x, y up to ``scale`` metres), and each
    key-pose target moves with the group of its frame, so (observation, next key pose) stays
    a pair a demo could hold. A target's frame is chosen as the key-pose head's seeding
    chooses it: the nearest entry, not the object in the fingers (the agent's ``qpos`` says
    which, :func:`~topic_rl.poses.nearest_held`), or the tcp, farther by
    :func:`~topic_rl.modules.keypose_head.tcp_frame_cost`; a target in the tcp's frame does
    not move. A point set (a drawn shape's corners) also turns about the vertical, by a random
    angle, on its point nearest the tcp, and a target at one of its points moves with that
    point. A group stays where it is when it is near the tcp (about to be grasped), holds
    the object in the fingers, or is near a target that is not its own (a cube that the held
    cube is released onto). ``<a>_to_<b>_pos`` entries are recomputed from the moved
    positions; entries are replaced, not written into.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"extra": {
        ...     "tcp_pose": torch.tensor([[0.0, 0, 0.2, 1, 0, 0, 0]]),
        ...     "obj_pose": torch.tensor([[0.1, 0, 0.02, 1, 0, 0, 0]]),
        ...     "goal_pos": torch.tensor([[-0.1, 0.1, 0.02]])}},
        ...     "action_chunk": torch.tensor([[[0.1, 0, 0.05, 1, 0, 0, 0, 1]]])}, [1])
        >>> shift_objects(td, 0.05)
        >>> moved = td["observation", "extra", "obj_pose"][0, :3] - torch.tensor([0.1, 0, 0.02])
        >>> torch.allclose(td["action_chunk"][0, 0, :3] - torch.tensor([0.1, 0, 0.05]), moved)
        True
    """
    from topic_rl.modules.tokenizers import TCP_KEY

    obs = td.get("observation")
    batch = obs.batch_size
    keys = []  # (entry, point index in a point set or -1)
    for key in obs.keys(include_nested=True, leaves_only=True):
        key = (key,) if isinstance(key, str) else tuple(key)
        numel = obs.get(key).reshape(*batch, -1).shape[-1]
        if key != TCP_KEY and is_frame_entry(key, numel):
            keys.append((key, -1))
        elif is_point_set(key, numel):
            keys += [(key, j) for j in range(numel // 3)]
    if not keys or TCP_KEY not in obs.keys(include_nested=True):
        return
    pos = torch.stack([obs.get(k)[..., :3] if j < 0 else obs.get(k)[..., 3 * j : 3 * j + 3]
                       for k, j in keys], -2)  # [*B, E, 3]
    tcp = obs.get(TCP_KEY)[..., :3]
    target = td.get(ACTION_KEY)  # [*B, K, 8]
    # groups: entries within `radius` of each other move together (closure by repeated spread),
    # and a point set's points with each other (a shape keeps its form)
    near = (pos[..., :, None, :] - pos[..., None, :, :]).norm(dim=-1) < radius  # [*B, E, E]
    same = _same_point_set(tuple(keys))
    near = near | same
    group = near.float()
    for _ in range(len(keys)):
        group = ((group @ near.float()) > 0).float()
    group = group.bool()
    shift = (torch.rand(*batch, len(keys), 3, generator=generator) * 2 - 1) * scale
    shift[..., 2] = 0
    # a group's shift is its first member's (one shift per group)
    first = group.float().argmax(-1)  # [*B, E]: lowest index in each entry's group
    shift = torch.gather(shift, -2, first[..., None].expand(*first.shape, 3))
    # the object in the fingers (a full pose: the head's rule) and every entry of its group
    in_hand, holding = torch.zeros_like(pos[..., 0], dtype=torch.bool), None
    full = [i for i, (k, j) in enumerate(keys) if j < 0 and obs.get(k).shape[-1] == 7 and holdable(k[-1])]
    if full and QPOS in obs.keys(include_nested=True):
        holding, which = nearest_held(pos[..., full, :], tcp, obs.get(QPOS))  # [*B]
        index = torch.tensor(full, device=pos.device)[which]
        in_hand = torch.gather(group, -1, index[..., None, None].expand(*index.shape, len(keys), 1))[..., 0]
        in_hand = in_hand & holding[..., None]
    to_target = (target[..., :, None, :3] - pos[..., None, :, :]).norm(dim=-1)  # [*B, K, E]
    to_frame = to_target.masked_fill(in_hand[..., None, :], float("inf"))
    to_tcp = (target[..., :3] - tcp[..., None, :]).norm(dim=-1) + tcp_frame_cost(target[..., :3], tcp, holding)
    by_tcp = to_tcp < to_frame.min(-1).values  # [*B, K]: the target moves with the tcp: not at all
    anchor = to_frame.argmin(-1)  # [*B, K]
    anchored = torch.gather(group, -2, anchor[..., None].expand(*anchor.shape, len(keys)))  # [*B, K, E]
    anchored = anchored & ~by_tcp[..., None]
    blocked = ((to_target < radius) & ~anchored).any(-2)
    held = ((pos - tcp[..., None, :]).norm(dim=-1) < radius) | in_hand
    stays = torch.einsum("...ij,...j->...i", group.float(), (held | blocked).float()) > 0
    shift = shift * (~stays)[..., None].to(shift.dtype) + _turn_point_sets(pos, tcp, keys, generator)
    obs = obs.clone(False)
    moved, points = {}, {}
    for i, (key, j) in enumerate(keys):
        if j >= 0:  # a point set's points, written back together below
            points.setdefault(key, []).append(pos[..., i, :] + shift[..., i, :])
            continue
        value = obs.get(key)
        moved[key[-1].rsplit("_", 1)[0]] = pos[..., i, :] + shift[..., i, :]
        obs.set(key, torch.cat([value[..., :3] + shift[..., i, :].to(value.dtype), value[..., 3:]], -1))
    for key, new in points.items():
        new = torch.stack(new, -2)  # [*B, k, 3]
        obs.set(key, new.flatten(-2).to(obs.get(key).dtype))
        moved[key[-1]] = new
    moved["tcp"] = tcp
    for key in list(obs.keys(include_nested=True, leaves_only=True)):
        key = (key,) if isinstance(key, str) else tuple(key)
        name = key[-1]
        if key[0] == "extra" and name.endswith("_pos") and "_to_" in name:
            a, b = (_moved_name(moved, n) for n in name[: -len("_pos")].split("_to_", 1))
            if a is not None and b is not None:
                va, vb = moved[a], moved[b]
                if vb.dim() > va.dim():  # to each point of a set (tcp_to_verts_pos)
                    va = va.unsqueeze(-2)
                elif va.dim() > vb.dim():
                    vb = vb.unsqueeze(-2)
                old = obs.get(key)
                vec = vb - va
                if vec.numel() == old.numel():
                    obs.set(key, vec.reshape(old.shape).to(old.dtype))
    td.set("observation", obs)
    target_shift = torch.gather(shift, -2, anchor[..., None].expand(*anchor.shape, 3))  # [*B, K, 3]
    target_shift = target_shift * (~by_tcp)[..., None].to(target_shift.dtype)
    td.set(ACTION_KEY, torch.cat([target[..., :3] + target_shift.to(target.dtype), target[..., 3:]], -1))
