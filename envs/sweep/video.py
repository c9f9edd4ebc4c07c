"""Videos of episodes with every frame the env renders: :class:`RecordVideo`.

Gymnasium's :class:`gymnasium.wrappers.RecordVideo` keeps one frame per step: the last
of a list when the env renders ``"rgb_array_list"``. The sweep env renders several
frames per sweep and per fan (:data:`envs.sweep.env.RENDER_VIEWS_PER_SWEEP`), so a
scan of a handful of long segments would give a handful of frames. This subclass
keeps them all; with ``render_mode="rgb_array"`` it records what Gymnasium's does.
"""

from __future__ import annotations

import numpy as np
from gymnasium import logger
from gymnasium.wrappers import RecordVideo as GymnasiumRecordVideo


class RecordVideo(GymnasiumRecordVideo):
    """:class:`gymnasium.wrappers.RecordVideo` that records every frame of a list
    render (same arguments and files).

    >>> import gymnasium as gym, envs
    >>> from envs.sweep.video import RecordVideo
    >>> env = RecordVideo(gym.make("RoboUS/LumbarSweepOracle-v1",
    ...                            render_mode="rgb_array_list"), "videos")
    """

    def _capture_frame(self) -> None:
        """Gymnasium's frame capture, keeping every frame of a list."""
        assert self.recording, "Cannot capture a frame, recording wasn't started."
        frames = self.env.render()
        frames = frames if isinstance(frames, list) else [frames]
        if not frames:
            logger.warn("env.render() returned no new frame: nothing captured")
            return
        if not all(isinstance(f, np.ndarray) for f in frames):
            self.stop_recording()
            logger.warn(f"Recording stopped: env.render() returned {type(frames[0])}, "
                        f"not an np.ndarray frame")
            return
        self.render_history += frames
        self.recorded_frames += frames
