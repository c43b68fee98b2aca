"""Two corrections to ManiSkill 3.0.1's ``replay_trajectory``, applied while we convert demos.

1. **Failed replays leak into the next saved demo.** The replay tool records with
   ``RecordEpisode(save_on_reset=False)`` and flushes only successful replays; the steps of a
   failed one stay in the recording buffer and are saved in front of the next successful
   demo (seen: a 124-step demo saved with 301 steps, the first 177 from the failed seed).
   :class:`DiscardFailedReplays` drops an unflushed buffer at every reset.
2. **Delta end-effector conversion ignores a rotated robot base.**
   ``from_pd_joint_pos_to_ee`` computes the delta pose in the world frame, while
   ``pd_ee_delta_pose`` applies it in the robot's base frame. For a robot whose base is yawed
   (RollBall-v1: -90 degrees) every correction is turned and tracking diverges within a few
   steps (0 of 20 RollBall demos converted; 16 of 20 with the fix). For an unrotated base
   the two frames agree and the fix changes nothing. :func:`base_frame_converter` expresses
   both poses in the base frame before taking the difference.

:func:`patched_replay` applies both for the duration of a ``with`` block. Each fix checks
that ManiSkill's code is the code it corrects and fails loudly otherwise, so an upgraded
ManiSkill cannot silently get a wrong patch.
"""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Iterator

from mani_skill.trajectory import replay_trajectory
from mani_skill.trajectory.utils.actions import conversion
from mani_skill.utils.wrappers.record import RecordEpisode


class DiscardFailedReplays(RecordEpisode):
    """``RecordEpisode`` that forgets an episode left unflushed when the env resets."""

    def reset(self, *args, **kwargs):
        if not self.save_on_reset and self._trajectory_buffer is not None:
            self.flush_trajectory(save=False)
        return super().reset(*args, **kwargs)


_WORLD_DELTA_P = "delta_position = target_ee_pose_pin.p - ee_link.pose.p"
_WORLD_DELTA_Q = "delta_q = (ee_link.pose.sp * target_ee_pose_pin.sp.inv()).q"
_BASE = "arm_controller.articulation.pose.sp"
_BASE_DELTA_P = (
    f"delta_position = torch.tensor(({_BASE}.inv() * target_ee_pose_pin.sp).p"
    f" - ({_BASE}.inv() * ee_link.pose.sp).p)[None]"
)
_BASE_DELTA_Q = (
    f"delta_q = (({_BASE}.inv() * ee_link.pose.sp) * ({_BASE}.inv() * target_ee_pose_pin.sp).inv()).q"
)


def base_frame_converter():
    """ManiSkill's ``from_pd_joint_pos_to_ee`` with its delta pose taken in the base frame."""
    source = inspect.getsource(conversion.from_pd_joint_pos_to_ee)
    if _WORLD_DELTA_P not in source or _WORLD_DELTA_Q not in source:
        raise RuntimeError(
            "mani_skill.trajectory.utils.actions.conversion.from_pd_joint_pos_to_ee is not the "
            "ManiSkill 3.0.1 code topic_rl.data.maniskill_fixes corrects; check whether the "
            "base-frame fix is still needed for this ManiSkill version and update the fix"
        )
    source = source.replace(_WORLD_DELTA_P, _BASE_DELTA_P).replace(_WORLD_DELTA_Q, _BASE_DELTA_Q)
    namespace = dict(vars(conversion))
    exec(compile(source, conversion.__file__, "exec"), namespace)  # noqa: S102 - patched copy
    return namespace["from_pd_joint_pos_to_ee"]


@contextlib.contextmanager
def patched_replay() -> Iterator[None]:
    """Run ManiSkill's replay tool with both corrections in place."""
    saved = (replay_trajectory.wrappers.RecordEpisode, conversion.from_pd_joint_pos_to_ee)
    replay_trajectory.wrappers.RecordEpisode = DiscardFailedReplays
    conversion.from_pd_joint_pos_to_ee = base_frame_converter()
    try:
        yield
    finally:
        replay_trajectory.wrappers.RecordEpisode, conversion.from_pd_joint_pos_to_ee = saved
