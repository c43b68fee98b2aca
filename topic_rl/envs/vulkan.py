"""Point SAPIEN at a Vulkan device before it is imported.

SAPIEN needs Vulkan even for ``obs_mode="state"``. On GPU machines the driver's ICD works and
nothing here changes it. On CPU-only machines ``tools/setup_vulkan.sh`` extracts Mesa's
lavapipe into a project-local folder; :func:`configure_vulkan` makes this process (and the
subprocesses it starts) use it:

- ``VK_ICD_FILENAMES`` / ``VK_DRIVER_FILES`` name the extracted ICD json,
- the extracted libraries are preloaded (``RTLD_GLOBAL``) so that lavapipe's dependencies
  (a newer libdrm, the Vulkan loader) resolve to them rather than to older system copies,
- ``LD_LIBRARY_PATH`` is extended for child processes (ManiSkill's planner/replay tools).

Example:
    >>> from topic_rl.envs.vulkan import configure_vulkan
    >>> configure_vulkan()  # doctest: +SKIP
"""

from __future__ import annotations

import ctypes
import glob
import os
import sys
import warnings
from pathlib import Path

_CONFIGURED: Path | None | bool = False
_GPU_ICD_GLOBS = (
    "/usr/share/vulkan/icd.d/nvidia*.json",
    "/etc/vulkan/icd.d/nvidia*.json",
)


def vulkan_dir() -> Path:
    """Folder holding the project's lavapipe (``$TOPIC_RL_VULKAN_DIR`` or ``<repo>/.vendor/vulkan``)."""
    env = os.environ.get("TOPIC_RL_VULKAN_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / ".vendor" / "vulkan"


def _preload(libdir: Path) -> None:
    # Only the libraries drivers link against; the drivers and layers themselves are loaded
    # by the Vulkan loader from the ICD json.
    pending = sorted(
        p
        for p in libdir.glob("*.so.*")
        if p.is_file() and not p.name.startswith(("libvulkan_", "libVkLayer_"))
    )
    # Load in dependency order by retrying until no progress: a library whose dependency is
    # itself one of the extracted ones loads once that dependency is resident.
    while pending:
        failed = []
        for path in pending:
            try:
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
            except OSError:
                failed.append(path)
        if len(failed) == len(pending):
            break
        pending = failed


def configure_vulkan() -> Path | None:
    """Use the project-local lavapipe when present and no GPU driver or user choice exists.

    Returns the ICD json in use, or ``None`` when the environment was left as it is. Must run
    before ``sapien`` is imported; ``topic_rl.envs`` calls it on import.
    """
    global _CONFIGURED
    if _CONFIGURED is not False:
        return _CONFIGURED  # type: ignore[return-value]
    _CONFIGURED = None
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        return None  # the user chose a driver
    gpu = any(glob.glob(g) for g in _GPU_ICD_GLOBS) and os.path.exists("/dev/nvidiactl")
    if gpu and not os.environ.get("TOPIC_RL_FORCE_LAVAPIPE"):
        return None  # an NVIDIA driver and device: leave them alone
    root = vulkan_dir()
    icd = root / "icd.json"
    libdir_file = root / "libdir"
    if not icd.is_file() or not libdir_file.is_file():
        return None
    libdir = Path(libdir_file.read_text().strip())
    if "sapien" in sys.modules:
        warnings.warn(
            "sapien was imported before topic_rl, so it may not find the project's Vulkan "
            "device: import topic_rl before sapien or mani_skill",
            stacklevel=2,
        )
    os.environ["VK_ICD_FILENAMES"] = str(icd)
    os.environ["VK_DRIVER_FILES"] = str(icd)
    old = os.environ.get("LD_LIBRARY_PATH", "")
    os.environ["LD_LIBRARY_PATH"] = f"{libdir}:{old}" if old else str(libdir)
    _preload(libdir)
    _CONFIGURED = icd
    return icd


def check_device() -> int:
    """Print SAPIEN's device summary; return 0 when a supported device exists, else 1."""
    configure_vulkan()
    try:
        import sapien

        summary = sapien.render.get_device_summary()
        sapien.render.RenderSystem()  # raises when no supported device exists
    except Exception as err:  # noqa: BLE001 - report any failure as "no device"
        print(f"vulkan: no usable device ({err})")
        return 1
    print(summary)
    return 0
