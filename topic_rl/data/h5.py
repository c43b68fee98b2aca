"""Read ManiSkill trajectory files (``.h5`` + ``.json``) into per-episode TensorDicts.

ManiSkill stores ``traj_<i>`` groups with ``obs`` (T+1 steps, nested for dict observation
modes), ``actions``, ``rewards``, ``success``, ``terminated``, ``truncated`` (T steps). A
damaged or truncated file raises :class:`~topic_rl.data.store.DemoCacheError` naming the file,
never an exception from deep inside h5py.

Example:
    >>> from topic_rl.data.h5 import read_maniskill_trajectories
    >>> episodes = read_maniskill_trajectories("PushCube.state_dict.pd_ee_delta_pose.physx_cpu.h5")  # doctest: +SKIP
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from topic_rl.data.store import DemoCacheError

_HINT = "the file is damaged or was written partially; regenerate it (python tools/make_demos.py)"


def _read_group(group) -> TensorDict | torch.Tensor:
    import h5py

    if isinstance(group, h5py.Dataset):
        return torch.from_numpy(np.asarray(group[()]))
    return {k: _read_group(group[k]) for k in group.keys()}


def _as_td(value, batch: int):
    if isinstance(value, dict):
        return TensorDict({k: _as_td(v, batch) for k, v in value.items()}, batch_size=[batch])
    return value


def _flag(group, key: str, steps: int) -> torch.Tensor:
    if key in group:
        return torch.from_numpy(np.asarray(group[key][()])).to(torch.bool).reshape(steps, 1)
    return torch.zeros(steps, 1, dtype=torch.bool)


def read_maniskill_trajectories(path: str | Path) -> list[tuple[dict, TensorDict]]:
    """Episodes of a ManiSkill trajectory file as ``(episode_json, transitions)`` pairs.

    ``transitions`` is a TensorDict of T steps in TorchRL layout (``observation``,
    ``action``, ``("next", ...)``) built from the file's T+1 observations.
    """
    import h5py

    path = Path(path)
    json_path = path.with_suffix(".json")
    try:
        meta = json.loads(json_path.read_text())
        episodes = meta["episodes"]
    except FileNotFoundError:
        raise DemoCacheError(f"{json_path}: missing (ManiSkill writes it beside {path.name}); {_HINT}") from None
    except (ValueError, KeyError, TypeError) as err:
        raise DemoCacheError(f"{json_path}: not a ManiSkill trajectory index ({err}); {_HINT}") from None
    out = []
    try:
        with h5py.File(path, "r") as f:
            for ep in episodes:
                name = f"traj_{ep['episode_id']}"
                if name not in f:
                    raise DemoCacheError(f"{path}: {name} listed in {json_path.name} is missing; {_HINT}")
                g = f[name]
                actions = torch.from_numpy(np.asarray(g["actions"][()]))
                t = actions.shape[0]
                if "obs" not in g:
                    raise DemoCacheError(
                        f"{path}: {name} has no observations (a raw planner file); convert it "
                        "with ManiSkill's replay_trajectory first (-o <obs_mode> --save-traj)"
                    )
                obs = _as_td(_read_group(g["obs"]), t + 1)
                if obs.shape[0] != t + 1:
                    raise DemoCacheError(f"{path}: {name} has {obs.shape[0]} observations for {t} actions; {_HINT}")
                terminated, truncated = _flag(g, "terminated", t), _flag(g, "truncated", t)
                reward = (torch.from_numpy(np.asarray(g["rewards"][()])).float().reshape(t, 1)
                          if "rewards" in g else torch.zeros(t, 1))
                td = TensorDict(
                    {
                        "observation": obs[:-1],
                        "action": actions.float(),
                        "step": torch.arange(t),
                        "next": TensorDict(
                            {
                                "observation": obs[1:],
                                "reward": reward,
                                "terminated": terminated,
                                "truncated": truncated,
                                "done": terminated | truncated,
                                "success": _flag(g, "success", t),
                            },
                            batch_size=[t],
                        ),
                    },
                    batch_size=[t],
                )
                out.append((ep, td))
    except DemoCacheError:
        raise
    except (OSError, KeyError, ValueError) as err:
        raise DemoCacheError(f"{path}: cannot read ManiSkill trajectories ({err}); {_HINT}") from None
    return out
