"""The step limit of an episode: the env's own ``max_steps``, or an outer TimeLimit's.

Gymnasium's :class:`gymnasium.wrappers.TimeLimit` (added by ``gymnasium.make`` from the
registered ``max_episode_steps`` or the ``max_episode_steps=`` argument, or applied by
hand) truncates from outside: the env would not know that a step is the last one, so
it could not do its end-of-episode work (complete every level again from the last
surface, the EMD of the final shapes, ``end_reason``, ``info["final"]``). So at reset
the env looks for the TimeLimit wrappers in the call chain that is resetting it
(:func:`outer_time_limits`) and takes the smallest of their limits and ``max_steps`` as
its step budget (:func:`outer_step_limit`): the step an outer TimeLimit truncates is then one
the env ends itself with ``"step_budget"``, and the ``steps_used`` observation is
measured against the limit that really applies.
"""

from __future__ import annotations

import sys

from gymnasium.wrappers import TimeLimit

#: Frames of the call stack searched for TimeLimit wrappers (wrapper stacks are shallow).
MAX_FRAMES = 64


def outer_time_limits(env, max_frames: int = MAX_FRAMES) -> list[int]:
    """``max_episode_steps`` of each TimeLimit wrapper around ``env`` (the unwrapped env)
    whose ``reset`` is on the call stack, innermost first."""
    limits, frame = [], sys._getframe(1)
    for _ in range(max_frames):
        if frame is None:
            break
        owner = frame.f_locals.get("self")
        if isinstance(owner, TimeLimit) and owner.unwrapped is env \
                and owner._max_episode_steps is not None:
            limits.append(int(owner._max_episode_steps))
        frame = frame.f_back
    return limits


def outer_step_limit(env) -> int | None:
    """The smallest ``max_episode_steps`` of the TimeLimit wrappers resetting ``env``
    (None without one); call it from ``env.reset``."""
    return min(outer_time_limits(env), default=None)
