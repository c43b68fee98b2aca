"""Library chatter to a log file, the run's own messages to the terminal.

ManiSkill logs a warning for every built-in scene actor without an initial pose (PushCube's
``goal_region``) at every env start, and SAPIEN, gymnasium and torchrl warn about things a
user of this project does not act on. A run of the grid starts hundreds of envs, so these
drown what the run says itself. :func:`library_logs_to` sends ManiSkill's logger and the
warnings raised inside those libraries to a file; warnings raised by this project's own code
(a config that will not do what it says) still reach the terminal.

Example:
    >>> from topic_rl.logs import library_logs_to
    >>> library_logs_to("outputs/run/library.log")  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

LIBRARIES = ("mani_skill", "sapien", "gymnasium", "torchrl", "tensordict", "torch", "wandb",
             "transformers", "sentence_transformers", "pytorch_kinematics")
MANISKILL_LOGGER = "mani_skill "  # ManiSkill's logger name has a trailing space

_handler: logging.Handler | None = None
_show_original = None


def _from_library(filename: str) -> bool:
    parts = Path(filename).parts
    return any(lib in parts for lib in LIBRARIES)


def _show(message, category, filename, lineno, file=None, line=None):
    if _from_library(filename) and _handler is not None:
        text = warnings.formatwarning(message, category, filename, lineno, line).rstrip()
        _handler.emit(logging.LogRecord("py.warnings", logging.WARNING, filename, lineno, text, None, None))
        return
    _show_original(message, category, filename, lineno, file, line)


def library_logs_to(path: str | Path) -> Path:
    """Send ManiSkill's log records and the libraries' warnings to ``path`` (appended; a later
    call moves them to its own file). Returns the path."""
    global _handler, _show_original
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    logger = logging.getLogger(MANISKILL_LOGGER)
    for old in list(logger.handlers):
        logger.removeHandler(old)
        if old is _handler:
            old.close()
    logger.addHandler(handler)
    logger.propagate = False
    _handler = handler
    if warnings.showwarning is not _show:  # (re)installed: warnings.catch_warnings restores its own
        _show_original = warnings.showwarning
        warnings.showwarning = _show
    return path


__all__ = ["library_logs_to"]
