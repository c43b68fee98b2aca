"""Demonstrations on disk: one memory-mapped TensorDict per task, in a content-keyed cache.

An entry is a directory ``<cache>/demos/<key>/`` holding the TensorDict (``td/``) and a
``topic_rl_demos.json`` manifest written *last*: an entry without a readable manifest, or one
whose TensorDict disagrees with it, is not a valid entry, so a write that was killed half-way
is never read back as data. Writes go to ``<key>.partial/`` and are renamed into place.

Layout of a task's TensorDict (batch dimension = transitions, episodes concatenated in seed
order, the convention of TorchRL's offline datasets):

- ``observation`` (tensor, or nested TensorDict for ``state_dict``/camera modes), ``action``
- ``("next", k)`` for ``observation``, ``reward``, ``done``, ``terminated``, ``truncated``,
  ``success``
- ``episode`` (index within the task), ``step`` (index within the episode), ``seed``

Example:
    >>> from topic_rl.data.store import cache_root, load_demos
    >>> td = load_demos(cache_root() / "demos" / "PushCube-0123456789ab")  # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from topic_rl.data.version import DEMO_FORMAT_VERSION
from topic_rl.io import atomic_write_text

MANIFEST = "topic_rl_demos.json"


class DemoCacheError(RuntimeError):
    """A cache entry or demo file that is missing, incomplete or corrupt."""


def cache_root() -> Path:
    """``$TOPIC_RL_CACHE`` or ``~/.cache/topic_rl``."""
    return Path(os.environ.get("TOPIC_RL_CACHE", Path.home() / ".cache" / "topic_rl"))


def _atomic_write_json(path: Path, payload: dict) -> None:
    atomic_write_text(path, json.dumps(payload, indent=1, sort_keys=True))


def read_manifest(entry: Path) -> dict | None:
    """The manifest of a complete entry, or ``None`` when the entry is absent or incomplete."""
    path = Path(entry) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if manifest.get("format") != DEMO_FORMAT_VERSION:
        return None
    return manifest


def _file_sizes(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*")) if p.is_file()}


def save_demos(td: TensorDictBase, entry: Path, manifest: dict) -> Path:
    """Write ``td`` memory-mapped to ``entry`` atomically, with ``manifest`` as its marker."""
    entry = Path(entry)
    partial = entry.with_name(entry.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    td.memmap(partial / "td", num_threads=0)
    manifest = {
        **manifest,
        "files": _file_sizes(partial / "td"),
        "format": DEMO_FORMAT_VERSION,
        "num_transitions": int(td.batch_size[0]),
        "num_episodes": int(td["episode"].max().item()) + 1 if td.batch_size[0] else 0,
    }
    _atomic_write_json(partial / MANIFEST, manifest)
    if entry.exists():
        shutil.rmtree(entry)
    os.replace(partial, entry)
    return entry


def load_demos(entry: Path, *, regenerate_hint: str = "") -> TensorDictBase:
    """Load a task's demos (memory-mapped); raise :class:`DemoCacheError` if incomplete."""
    entry = Path(entry)
    hint = regenerate_hint or "rerun `python tools/make_demos.py --suite <suite>` to regenerate it"
    manifest = read_manifest(entry)
    if manifest is None:
        raise DemoCacheError(
            f"{entry}: no complete demo entry here (missing or unreadable {MANIFEST}); {hint}"
        )
    # A memory map over a truncated file reads past its end (SIGBUS): check sizes first.
    sizes = _file_sizes(entry / "td") if (entry / "td").is_dir() else {}
    bad = sorted(k for k, v in manifest.get("files", {}).items() if sizes.get(k) != v)
    if bad:
        raise DemoCacheError(
            f"{entry}: {len(bad)} data file(s) missing or truncated (e.g. {bad[0]}); "
            f"delete the folder and {hint}"
        )
    try:
        td = TensorDict.load_memmap(entry / "td")
    except Exception as err:  # noqa: BLE001 - any failure here means a damaged entry
        raise DemoCacheError(f"{entry}: demo data cannot be read ({err}); delete the folder and {hint}") from None
    n = manifest["num_transitions"]
    if td.batch_size != torch.Size([n]):
        raise DemoCacheError(
            f"{entry}: holds {tuple(td.batch_size)} transitions but its manifest says {n}; "
            f"delete the folder and {hint}"
        )
    if n and int(td["episode"].max()) + 1 != manifest["num_episodes"]:
        raise DemoCacheError(f"{entry}: episode count disagrees with its manifest; delete the folder and {hint}")
    return td


def episode_bounds(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """(start, length) of each episode in a concatenated demo TensorDict."""
    episode = td["episode"]
    _, counts = torch.unique_consecutive(episode, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    return starts, counts
