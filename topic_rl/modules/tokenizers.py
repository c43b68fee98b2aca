"""Observation and language tokenizers: inputs -> tokens of width C with validity masks.

- :class:`StateDictTokenizer`: one token per entry of ManiSkill's state dict (``agent/qpos``,
  ``extra/tcp_pose``, ...). Token = a shared projection of the zero-padded value plus a
  projection of the frozen text embedding of the entry's *name*, so a new task's new entries
  get meaningful tokens with no new parameters (register their names first). An entry wider
  than ``max_entry_dim`` (DrawSVG's 81 stroke-vertex numbers) becomes several tokens,
  one per ``max_entry_dim`` numbers, named ``"<entry> part 1"``, ``"<entry> part 2"``, ...
  With ``positions="tcp"`` the scene is seen from the gripper: every observed frame's
  position (:func:`tcp_relative`) is taken relative to the tcp's, so what the policy decides
  cannot follow where on the table the scene is (one demo then generalises to new object
  positions: BENCHMARKS.md, key poses).
- :class:`RGBDTokenizer` (the GPU path): patch tokens per camera plus a view embedding,
  plus proprioception tokens from a :class:`StateDictTokenizer`.
- :class:`LanguageProjection`: frozen instruction token embeddings -> width C.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from topic_rl.modules.text import FrozenTextEncoder
    >>> from topic_rl.modules.tokenizers import StateDictTokenizer
    >>> tok = StateDictTokenizer(width=64, max_entry_dim=16)
    >>> tok.register_names(["agent/qpos", "extra/tcp_pose"], FrozenTextEncoder())  # doctest: +SKIP
    >>> obs = TensorDict({"agent": {"qpos": torch.randn(4, 9)},
    ...                   "extra": {"tcp_pose": torch.randn(4, 7)}}, batch_size=[4])
    >>> tokens, mask = tok(obs)  # doctest: +SKIP
    >>> tokens.shape  # doctest: +SKIP
    torch.Size([4, 2, 64])
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

TEXT_DIM = 384  # all-MiniLM-L6-v2
POSITIONS = ("world", "tcp")
TCP_KEY = ("extra", "tcp_pose")
QVEL_KEY = ("agent", "qvel")
ARM_JOINTS = 7  # Panda: agent/qpos holds 7 arm joints, then the 2 fingers


def tcp_relative(observation: TensorDictBase) -> TensorDictBase:
    """``observation`` seen from the gripper: each frame entry's position
    (:func:`~topic_rl.modules.keypose_head.is_frame_entry`, and each point of a point set)
    minus the tcp's; the tcp keeps its
    height and rotation, its x and y become 0; ``agent/qpos`` keeps the fingers, its arm
    joints (which hold where the arm is) become 0. A translation of the whole scene over the
    table leaves the result unchanged. Rotations, velocities and relative vectors are kept.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> obs = TensorDict({"extra": {"tcp_pose": torch.tensor([[0.1, 0.2, 0.3, 1.0, 0, 0, 0]]),
        ...                             "goal_pos": torch.tensor([[0.4, 0.2, 0.3]])}}, [1])
        >>> tcp_relative(obs)["extra", "goal_pos"]
        tensor([[0.3000, 0.0000, 0.0000]])
    """
    from topic_rl.modules.keypose_head import (  # (keypose_head imports this module)
        is_frame_entry,
        is_point_set,
    )

    if TCP_KEY not in observation.keys(include_nested=True):
        raise KeyError("positions='tcp' needs extra/tcp_pose in the observation (state_dict mode)")
    out = observation.copy()  # a shallow copy: the caller's entries are not written
    tcp = observation.get(TCP_KEY)[..., :3]
    for key in observation.keys(include_nested=True, leaves_only=True):
        key = (key,) if isinstance(key, str) else tuple(key)
        value = observation.get(key)
        if key == TCP_KEY:
            out.set(key, torch.cat([torch.zeros_like(value[..., :2]), value[..., 2:]], -1))
        elif value.dim() > observation.batch_dims and is_frame_entry(key, value.shape[-1]):
            out.set(key, torch.cat([value[..., :3] - tcp, value[..., 3:]], -1))
        elif value.dim() > observation.batch_dims and is_point_set(key, value.shape[-1]):
            points = value.unflatten(-1, (-1, 3)) - tcp.unsqueeze(-2).to(value.dtype)
            out.set(key, points.flatten(-2))
        elif key == ("agent", "qpos"):
            out.set(key, torch.cat([torch.zeros_like(value[..., :ARM_JOINTS]), value[..., ARM_JOINTS:]], -1))
    return out


def entry_name(key: tuple[str, ...] | str) -> str:
    """The text a state entry's name is embedded from: ``("agent", "qpos")`` -> ``"agent qpos"``."""
    parts = (key,) if isinstance(key, str) else key
    return " ".join(p.replace("_", " ") for p in parts)


def token_names(key: tuple[str, ...] | str, numel: int, max_entry_dim: int) -> list[str]:
    """The names of the tokens an entry of ``numel`` numbers becomes: its own name, or one
    ``"<name> part k"`` per ``max_entry_dim`` numbers when it is wider."""
    name = entry_name(key)
    if numel <= max_entry_dim:
        return [name]
    return [f"{name} part {k + 1}" for k in range(-(-numel // max_entry_dim))]


class StateDictTokenizer(nn.Module):
    """One token per state-dict entry (see module docstring).

    Args:
        width: token width C.
        max_entry_dim: values are zero-padded to this many numbers; a wider entry is split
            into parts of this many (one token each, see module docstring).
        text_dim: width of the frozen name embeddings.
        obs_noise: std of Gaussian noise added to the normalised values in training mode
            only (a regulariser against compounding errors in closed loop); 0 disables it.
        positions: ``"world"``: values as observed; ``"tcp"``: frame positions relative to
            the tcp (:func:`tcp_relative`), in training, normalisation and inference alike.
        joint_velocities: ``False``: ``agent/qvel`` reads as zeros, in training and inference
            alike. A key-pose policy is queried where the executor has settled the arm, while a
            demo passes through its key frames moving: from one demo the velocities tell its
            phases apart, and a settled arm then looks like the demo's still start.
    """

    def __init__(self, width: int, max_entry_dim: int = 32, text_dim: int = TEXT_DIM,
                 obs_noise: float = 0.0, positions: str = "world", joint_velocities: bool = True):
        super().__init__()
        if positions not in POSITIONS:
            raise ValueError(f"positions must be one of {POSITIONS}, got {positions!r}")
        self.positions = positions
        self.joint_velocities = joint_velocities
        self.max_entry_dim = max_entry_dim
        self.obs_noise = obs_noise
        self.value_proj = nn.Linear(max_entry_dim, width)
        self.name_proj = nn.Linear(text_dim, width)
        self.names: dict[str, int] = {}
        # also return each token's name part (what an entry is, whatever its value): the
        # key-pose head chooses frames by it
        self.return_name_tokens = False
        self.register_buffer("name_table", torch.zeros(0, text_dim))
        # per-entry value normalisation (zero mean, unit std), fitted once per entry name
        self.register_buffer("value_mean", torch.zeros(0, max_entry_dim))
        self.register_buffer("value_std", torch.ones(0, max_entry_dim))
        self.register_buffer("value_fitted", torch.zeros(0, dtype=torch.bool))

    def register_names(self, keys: Iterable[tuple[str, ...] | str], encoder) -> None:
        """Embed token names once (frozen); call for every new task's entries before use.

        ``keys`` are entry keys (one token each: entries that fit ``max_entry_dim``) or token
        names from :func:`token_names`; :meth:`register_observations` finds both from data.
        """
        # sorted: the table's row order must not depend on the caller's (or a set's) order
        new = sorted({entry_name(k) for k in keys} - set(self.names))
        if not new:
            return
        emb = encoder.encode_sentences(new).to(self.name_table)
        for n in new:
            self.names[n] = len(self.names)
        self.name_table = torch.cat([self.name_table, emb])
        k = len(new)
        self.value_mean = torch.cat([self.value_mean, self.value_mean.new_zeros(k, self.max_entry_dim)])
        self.value_std = torch.cat([self.value_std, self.value_std.new_ones(k, self.max_entry_dim)])
        self.value_fitted = torch.cat([self.value_fitted, self.value_fitted.new_zeros(k)])

    def register_observations(self, observations: Iterable[TensorDictBase], encoder) -> None:
        """Register the tokens of every entry in ``observations`` (a wide entry: its parts)."""
        names = set()
        for obs in observations:
            obs = obs.exclude(*IMAGE_GROUPS)  # camera data is the RGB-D tokenizer's, not state
            for key in obs.keys(include_nested=True, leaves_only=True):
                value = obs.get(key)
                numel = value.reshape(*value.shape[:obs.batch_dims], -1).shape[-1]
                names.update(token_names(key, numel, self.max_entry_dim))
        self.register_names(names, encoder)

    @torch.no_grad()
    def fit_normalization(self, observations: Iterable[TensorDictBase], min_std: float = 1e-2) -> list[str]:
        """Per-entry mean/std from training observations, for entries not fitted before.

        Entries fitted earlier (say, in the base session) keep their statistics, so later
        sessions' few shots do not shift what the backbone learned on. Returns the names fitted.
        """
        values: dict[str, list[torch.Tensor]] = {}
        for obs in observations:
            obs = self._seen(obs.exclude(*IMAGE_GROUPS))
            for key in obs.keys(include_nested=True, leaves_only=True):
                for name, v in self._tokens_of(key, obs.get(key), obs.batch_dims):
                    if name in self.names and not self.value_fitted[self.names[name]]:
                        values.setdefault(name, []).append(v.reshape(-1, self.max_entry_dim))
        for name, parts in values.items():
            v = torch.cat(parts)
            i = self.names[name]
            self.value_mean[i] = v.mean(0)
            self.value_std[i] = v.std(0, unbiased=False).clamp_min(min_std)
            self.value_fitted[i] = True
        return sorted(values)

    def get_extra_state(self) -> dict:
        return {"names": dict(self.names)}

    def set_extra_state(self, state: dict) -> None:
        self.names = dict(state["names"])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the tables grow with the names registered: take the saved sizes
        for name in ("name_table", "value_mean", "value_std", "value_fitted"):
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _seen(self, observation: TensorDictBase) -> TensorDictBase:
        """The observation as this tokenizer reads it (``positions``, ``joint_velocities``)."""
        seen = tcp_relative(observation) if self.positions == "tcp" else observation
        if not self.joint_velocities and QVEL_KEY in seen.keys(include_nested=True):
            if seen is observation:
                seen = observation.copy()  # a shallow copy: the caller's entries are not written
            seen.set(QVEL_KEY, torch.zeros_like(seen.get(QVEL_KEY)))
        return seen

    def _tokens_of(self, key, value: torch.Tensor, batch_dims: int) -> list[tuple[str, torch.Tensor]]:
        """``[(token name, zero-padded values [*B, max_entry_dim])]`` of one entry."""
        value = value.float().reshape(*value.shape[:batch_dims], -1)
        names = token_names(key, value.shape[-1], self.max_entry_dim)
        value = F.pad(value, (0, len(names) * self.max_entry_dim - value.shape[-1]))
        return list(zip(names, value.split(self.max_entry_dim, -1)))

    def forward(self, observation: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens ``[*B, K, C]`` (entries in sorted key order, a wide entry's parts in
        order) and mask ``[*B, K]``."""
        observation = self._seen(observation)
        ids, values = [], []
        for key in sorted(observation.keys(include_nested=True, leaves_only=True)):
            for name, value in self._tokens_of(key, observation.get(key), observation.batch_dims):
                if name not in self.names:
                    raise KeyError(f"state entry {key} has no name embedding for token {name!r}: "
                                   "call register_observations(...) (or register_names) with this "
                                   "task's entries first")
                ids.append(self.names[name])
                values.append(value)
        values = torch.stack(values, -2)
        index = torch.tensor(ids, device=self.name_table.device)
        values = (values - self.value_mean[index]) / self.value_std[index]
        if self.training and self.obs_noise > 0:
            values = values + self.obs_noise * torch.randn_like(values)
        names = self.name_table[index]
        projected = self.value_proj(values)
        name_tokens = self.name_proj(names)
        tokens = projected + name_tokens
        mask = torch.ones(tokens.shape[:-1], dtype=torch.bool, device=tokens.device)
        if self.return_name_tokens:
            return tokens, mask, name_tokens.expand_as(tokens)
        return tokens, mask


IMAGE_GROUPS = ("sensor_data", "sensor_param")


class RGBDTokenizer(nn.Module):
    """Multi-view RGB-D tokens: patch tokens of every camera plus a view embedding, then
    proprioception (every non-camera state entry) as :class:`StateDictTokenizer` tokens.

    Each camera's ``rgb`` (uint8, ``[*B, H, W, 3]``) and ``depth`` (ManiSkill's int16
    millimetres, ``[*B, H, W, 1]``) are stacked into 4 channels (rgb / 255, depth in metres)
    and cut into ``patch_size`` patches by one shared strided convolution; every patch gets a
    learned position embedding and its camera's view embedding.

    Args:
        width: token width C.
        cameras: camera names under ``sensor_data`` (their order fixes the view embeddings).
        image_size: ``(H, W)`` of the cameras.
        patch_size: square patch side, dividing H and W.
        max_entry_dim: as :class:`StateDictTokenizer`, for the proprioception entries.
        depth_scale: depth units to metres (ManiSkill: millimetres).
        obs_noise: as :class:`StateDictTokenizer`, on the proprioception values.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> tok = RGBDTokenizer(32, ["base_camera"], (64, 64), patch_size=16)
        >>> cam = {"rgb": torch.zeros(2, 64, 64, 3, dtype=torch.uint8),
        ...        "depth": torch.zeros(2, 64, 64, 1, dtype=torch.int16)}
        >>> obs = TensorDict({"sensor_data": {"base_camera": cam}}, [2])
        >>> tok(obs)[0].shape  # 16 patches, no proprioception entry
        torch.Size([2, 16, 32])
    """

    def __init__(self, width: int, cameras: Sequence[str], image_size: tuple[int, int],
                 patch_size: int = 16, max_entry_dim: int = 32, text_dim: int = TEXT_DIM,
                 depth_scale: float = 1e-3, obs_noise: float = 0.0):
        super().__init__()
        h, w = image_size
        if h % patch_size or w % patch_size:
            raise ValueError(f"patch_size={patch_size} must divide the image size {image_size}")
        self.cameras, self.image_size, self.depth_scale = tuple(cameras), (h, w), depth_scale
        self.patch = nn.Conv2d(4, width, patch_size, stride=patch_size)
        self.position = nn.Parameter(torch.zeros((h // patch_size) * (w // patch_size), width))
        self.view = nn.Parameter(torch.zeros(len(self.cameras), width))
        nn.init.normal_(self.position, std=0.02)
        nn.init.normal_(self.view, std=0.02)
        self.state = StateDictTokenizer(width, max_entry_dim, text_dim, obs_noise=obs_noise)

    def _camera_tokens(self, data: TensorDictBase, batch_dims: int) -> torch.Tensor:
        tokens = []
        for i, name in enumerate(self.cameras):
            if name not in data.keys():
                raise KeyError(f"camera {name!r} not in the observation (it has "
                               f"{sorted(data.keys())}); build the tokenizer with those cameras")
            cam = data.get(name)
            rgb = cam.get("rgb").float() / 255.0
            depth = cam.get("depth").float() * self.depth_scale
            if tuple(rgb.shape[-3:-1]) != self.image_size:
                raise ValueError(f"camera {name!r} gives {tuple(rgb.shape[-3:-1])} images, the "
                                 f"tokenizer was built for {self.image_size}")
            x = torch.cat([rgb, depth], -1)  # [*B, H, W, 4]
            batch = x.shape[:batch_dims]
            x = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2)
            t = self.patch(x).flatten(2).transpose(1, 2) + self.position + self.view[i]
            tokens.append(t.reshape(*batch, *t.shape[1:]))
        return torch.cat(tokens, -2)

    def forward(self, observation: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens ``[*B, cameras * patches + entries, C]`` and mask."""
        images = self._camera_tokens(observation.get("sensor_data"), observation.batch_dims)
        proprio = observation.exclude(*IMAGE_GROUPS)
        if not list(proprio.keys(True, True)):
            tokens = images
        else:
            tokens = torch.cat([images, self.state(proprio)[0]], -2)
        return tokens, torch.ones(tokens.shape[:-1], dtype=torch.bool, device=tokens.device)


class LanguageProjection(nn.Module):
    """Frozen language token embeddings ``[*B, m, 384]`` -> tokens ``[*B, m, C]``."""

    def __init__(self, width: int, text_dim: int = TEXT_DIM):
        super().__init__()
        self.proj = nn.Linear(text_dim, width)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.proj(tokens), mask
