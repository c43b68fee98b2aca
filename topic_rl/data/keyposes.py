"""Key frames of stored demos and key-pose training targets (the RVT / PerAct action space).

A key frame is an observation index of a demo where the gripper's pose is worth reaching:
the end of a motion segment. Two rules find them, both functions of a stored demo (no second
copy of the data):

- :func:`peract_keyframes` (PerAct's rule, cleaned for ManiSkill's planner demos): a gripper
  command change; the arm stopped (every arm joint velocity below ``velocity_threshold``,
  the gripper command unchanged around it, at least ``stop_buffer`` steps after the last
  stop); the last step. Planner demos start still and decelerate at the end of every
  segment, so poses within ``min_distance`` / ``min_angle`` of the previous key pose with
  the same gripper, and stops less than ``min_gap`` steps before the next key frame, are
  dropped.
- :func:`path_error_keyframes` (AWE's rule, for continuous motions such as drawing): between
  gripper changes, the fewest waypoints whose linear interpolation reproduces the tcp path
  within ``epsilon`` metres.

A key pose is ``[8]`` = the tcp's world pose at the key frame (position, quaternion wxyz) and
the gripper command to hold from there on. :func:`add_keypose_targets` gives every
transition of a demo TensorDict its next ``K`` key poses as ``action_chunk`` ``[N, K, 8]``
and ``action_is_pad`` ``[N, K]`` (past the last key pose the last one is repeated), the keys
the dense action chunks use, so the replay buffers and BC losses take either.

What the rules read: ``observation/extra/tcp_pose``, ``observation/agent/qvel`` (state_dict
and camera observation modes hold both) and the gripper command, the action's seventh entry
(a robot without a gripper, ``panda_stick``, keeps it open: its actions have six).

Example:
    >>> from topic_rl.data.keyposes import KeyframeConfig, episode_keyframes  # doctest: +SKIP
    >>> episode_keyframes(demo_td, KeyframeConfig())  # doctest: +SKIP
    [0, 23, 41, 55, 74]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from topic_rl.data.store import episode_bounds
from topic_rl.poses import quat_angle

KEYPOSE_DIM = 8  # position 3, quaternion 4 (wxyz), gripper command 1
RULES = ("peract", "path_error")
TCP_KEY = ("observation", "extra", "tcp_pose")
QVEL_KEY = ("observation", "agent", "qvel")
GRIPPER_OPEN = 1.0  # the Panda's gripper command after a reset
GRIPPER_INDEX = 6  # pd_ee_delta_pose: position 3, rotation 3, then the gripper (if the robot has one)


@dataclass(frozen=True)
class KeyframeConfig:
    """How key frames are found (see module docstring); a suite task may override the rule."""

    rule: str = "peract"
    velocity_threshold: float = 0.1  # rad/s, every arm joint
    stop_buffer: int = 4  # steps after a stop before another may count (PerAct's)
    min_distance: float = 0.005  # m: closer to the previous key pose (same gripper) is dropped
    min_angle: float = 0.05  # rad (about 3 degrees)
    min_gap: int = 6  # a stop this close before the next key frame is dropped
    epsilon: float = 0.005  # path_error: m of tolerated deviation from the demo's tcp path
    arm_joints: int = 7

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"keyframes rule must be one of {RULES}, got {self.rule!r}")


class KeyframeError(ValueError):
    """A demo that lacks what key frames are computed from."""


def _gripper_changes(gripper: np.ndarray) -> list[int]:
    """Observation indices where the gripper command changes (the reset state counts as the
    command before step 0: PushCube's demos close the gripper at once)."""
    prev = np.concatenate([[GRIPPER_OPEN], gripper[:-1]])
    return [int(i) for i in np.nonzero(np.abs(gripper - prev) > 1e-3)[0]]


def peract_keyframes(tcp: torch.Tensor, qvel: torch.Tensor, gripper: torch.Tensor,
                     cfg: KeyframeConfig = KeyframeConfig()) -> list[int]:
    """PerAct's key frames of one episode, cleaned (module docstring).

    ``tcp`` ``[T + 1, 7]`` (every observation, the final one included), ``qvel`` ``[T, J]``
    and ``gripper`` ``[T]`` (the commands) -> sorted observation indices in ``[0, T]``.
    """
    steps = len(gripper)
    g = gripper.detach().cpu().numpy().astype(np.float64)
    changes = set(_gripper_changes(g))
    still = (qvel[:, : cfg.arm_joints].abs() < cfg.velocity_threshold).all(-1).tolist()
    candidates: list[tuple[int, str]] = []
    buffer = 0
    for i in range(steps):
        if i in changes:
            candidates.append((i, "gripper"))
        steady = 2 <= i < steps - 1 and g[i - 2] == g[i - 1] == g[i] == g[i + 1]
        stopped = buffer <= 0 and still[i] and steady and i > 0
        if stopped and i not in changes:
            candidates.append((i, "stop"))
        buffer = cfg.stop_buffer if stopped else buffer - 1
    candidates.append((steps, "last"))
    # the gripper command a key pose holds: the one issued at that step (the last one at the end)
    command = lambda i: g[min(i, steps - 1)]  # noqa: E731

    # a stop just before another key frame is the deceleration into it
    kept: list[tuple[int, str]] = []
    for k, (i, kind) in enumerate(candidates):
        nxt = candidates[k + 1] if k + 1 < len(candidates) else None
        if kind == "stop" and nxt is not None and nxt[0] - i < cfg.min_gap:
            continue
        kept.append((i, kind))
    # poses that barely move from the previous key pose (same gripper) add nothing
    out: list[int] = []
    ref_pose, ref_grip = tcp[0], GRIPPER_OPEN
    for i, kind in kept:
        dist = (tcp[i, :3] - ref_pose[:3]).norm().item()
        angle = quat_angle(tcp[i, 3:], ref_pose[3:]).item()
        same = command(i) == ref_grip
        if same and dist < cfg.min_distance and angle < cfg.min_angle and kind != "last":
            continue
        if out and same and i - out[-1] <= 1 and kind != "gripper":
            out.pop()  # adjacent duplicates: keep the later one
        out.append(i)
        ref_pose, ref_grip = tcp[i], command(i)
    if len(out) > 1 and out[-1] == out[-2]:
        out.pop()
    return sorted(set(out))


def _segment_waypoints(pos: np.ndarray, eps: float) -> list[int]:
    """Fewest indices (first and last included) whose piecewise-linear path stays within
    ``eps`` of every point of ``pos [n, 3]`` (dynamic programming, as AWE)."""
    n = len(pos)
    if n <= 2:
        return list(range(n))
    # ok[i, j]: the segment i -> j covers every point between them
    ok = np.zeros((n, n), dtype=bool)
    for i in range(n - 1):
        ok[i, i + 1] = True
        if i + 2 >= n:
            continue
        a = pos[i]
        ends = pos[i + 2:]  # j = i + 2 ..
        mids = pos[i + 1 : n - 1]  # k = i + 1 .. n - 2
        seg = ends - a  # [J, 3]
        length2 = (seg * seg).sum(-1).clip(min=1e-12)
        rel = mids - a  # [K, 3]
        t = (rel @ seg.T / length2).clip(0, 1)  # [K, J]
        closest = a + t[..., None] * seg[None]
        dist = np.linalg.norm(mids[:, None] - closest, axis=-1)  # [K, J]
        # point k counts for segment j only when it lies between i and j
        between = np.arange(i + 1, n - 1)[:, None] < np.arange(i + 2, n)[None, :]
        worst = np.where(between, dist, 0.0).max(0)
        ok[i, i + 2:] = worst <= eps
    best = np.full(n, np.inf)
    prev = np.zeros(n, dtype=int)
    best[0] = 0
    for j in range(1, n):
        cand = np.where(ok[:j, j], best[:j] + 1, np.inf)
        prev[j] = int(cand.argmin())
        best[j] = cand[prev[j]]
    path, j = [], n - 1
    while j > 0:
        path.append(j)
        j = prev[j]
    return [0] + path[::-1]


def path_error_keyframes(tcp: torch.Tensor, gripper: torch.Tensor,
                         cfg: KeyframeConfig = KeyframeConfig(rule="path_error")) -> list[int]:
    """AWE-style waypoints of one episode: gripper changes, the last step, and between them
    the fewest tcp positions whose linear interpolation stays within ``cfg.epsilon``."""
    steps = len(gripper)
    g = gripper.detach().cpu().numpy().astype(np.float64)
    bounds = sorted({0, steps, *_gripper_changes(g)})
    pos = tcp[:, :3].detach().cpu().numpy().astype(np.float64)
    out = set(_gripper_changes(g)) | {steps}
    for a, b in zip(bounds[:-1], bounds[1:]):
        out |= {a + k for k in _segment_waypoints(pos[a : b + 1], cfg.epsilon) if a + k > 0}
    return sorted(out)


def _episode_arrays(ep: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    keys = ep.keys(include_nested=True)
    for key in (TCP_KEY, QVEL_KEY):
        if key not in keys:
            raise KeyframeError(
                f"demo has no {'/'.join(key)} entry: key frames need state_dict (or camera) "
                "observations; set the suite's obs_mode to state_dict and regenerate the demos")
    tcp = torch.cat([ep.get(TCP_KEY), ep.get(("next",) + TCP_KEY)[-1:]]).float()
    action = ep.get("action")
    if action.shape[-1] > GRIPPER_INDEX:
        gripper = action[:, GRIPPER_INDEX].float()
    else:  # a robot without a gripper (panda_stick: 6 numbers, its last one a rotation)
        gripper = torch.full(action.shape[:1], GRIPPER_OPEN)
    return tcp, ep.get(QVEL_KEY).float(), gripper


def episode_keyframes(ep: TensorDictBase, cfg: KeyframeConfig = KeyframeConfig()) -> list[int]:
    """Key frames (observation indices, the final observation being ``len(ep)``) of one
    episode's transitions."""
    tcp, qvel, gripper = _episode_arrays(ep)
    if cfg.rule == "path_error":
        return path_error_keyframes(tcp, gripper, cfg)
    return peract_keyframes(tcp, qvel, gripper, cfg)


def episode_keyposes(ep: TensorDictBase, cfg: KeyframeConfig = KeyframeConfig()
                     ) -> tuple[list[int], torch.Tensor]:
    """An episode's key frames and their key poses ``[num_keyframes, 8]``."""
    frames = episode_keyframes(ep, cfg)
    tcp, _, gripper = _episode_arrays(ep)
    steps = len(gripper)
    grip = torch.stack([gripper[min(i, steps - 1)] for i in frames])
    return frames, torch.cat([tcp[frames], grip.unsqueeze(-1)], -1)


SAMPLES = ("arrivals", "all")


def add_keypose_targets(td: TensorDictBase, horizon: int = 1, cfg: KeyframeConfig = KeyframeConfig(),
                        samples: str = "all", window: int = 6) -> TensorDictBase:
    """Give each transition its next ``horizon`` key poses: ``action_chunk [N, K, 8]`` and
    ``action_is_pad [N, K]`` (module docstring), and ``keyframe`` ``[N]`` (the observation
    index, within the episode, of the next key frame).

    ``samples="arrivals"`` keeps only the observations a key-pose policy is queried from: the
    first ``window + 1`` of each episode and of each key frame on (the executor queries on
    arrival, after a gripper change's hold), as PerAct trains on key-frame observations. The
    steps on the way to a key pose, whose targets flip from one key pose to the next a
    millimetre apart, are left out (what training uses: :class:`~topic_rl.data.buffers.ActionTargets`).
    ``"all"`` keeps every transition (each one's next key poses, for inspection).
    """
    if horizon < 1:
        raise ValueError(f"key-pose horizon must be >= 1, got {horizon}")
    if samples not in SAMPLES:
        raise ValueError(f"key-pose samples must be one of {SAMPLES}, got {samples!r}")
    starts, lengths = episode_bounds(td)
    chunks, pads, nexts, keep = [], [], [], []
    for start, length in zip(starts.tolist(), lengths.tolist()):
        ep = td[start : start + length]
        frames, poses = episode_keyposes(ep, cfg)
        frames_t = torch.tensor(frames)
        # transition j (observation j) targets the first key frame after j; a key frame at 0
        # (the gripper closed at once) is the first observation's own target
        first = torch.searchsorted(frames_t, torch.arange(length), right=True)  # [length]
        if frames[0] == 0:
            first[0] = 0
        idx = first.unsqueeze(1) + torch.arange(horizon).unsqueeze(0)  # [length, K]
        pads.append(idx >= len(frames))
        idx = idx.clamp(max=len(frames) - 1)
        chunks.append(poses[idx])
        nexts.append(frames_t[first.clamp(max=len(frames) - 1)])
        arrive = torch.zeros(length, dtype=torch.bool)
        for f in [0, *frames]:
            arrive[f : f + window + 1] = True
        keep.append(arrive)
    td["action_chunk"] = torch.cat(chunks)
    td["action_is_pad"] = torch.cat(pads)
    td["keyframe"] = torch.cat(nexts)
    if samples == "arrivals":
        td = td[torch.cat(keep)]
    return td
