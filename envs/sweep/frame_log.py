"""The frames one env step acquired, kept for recorders (datasets, rerun).

With ``env.unwrapped.keep_frames = True`` the sweep env fills ``env.step_frames`` (a
:class:`FrameLog`) with every frame it hands the scan pipeline during a step: the
B-mode image as the probe showed it (simulated again for display, so the episode
computes nothing different), the tracked probe and image poses, the axial force and
the joint angles. The log is emptied at each ``reset`` and ``step``.

World frame of DESIGN.md, metres; times in seconds of scan time since the episode's
first sweep.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class FrameLog:
    """Frames of one step, in acquisition order (``n`` of them).

    Attributes:
        images: (n, H, W) uint8 B-mode (zeros where the face was not in contact).
        T_world_probe, T_world_image: (n, 4, 4) tracked poses (m; the image pose maps
            homogeneous pixel ``(col, row, 0, 1)`` to world m).
        force_n: (n,) axial contact force (N, positive pushing in).
        time_s: (n,) scan time (s).
        qpos: (n, 7) iiwa joint angles (rad).
        in_contact: (n,) bool, the image had acoustic contact.
        motion: (n,) ``"tilt"`` or ``"sweep"``: the motion that acquired the frame.
    """

    image_shape: tuple[int, int]
    images: np.ndarray = field(init=False)
    T_world_probe: np.ndarray = field(init=False)
    T_world_image: np.ndarray = field(init=False)
    force_n: np.ndarray = field(init=False)
    time_s: np.ndarray = field(init=False)
    qpos: np.ndarray = field(init=False)
    in_contact: np.ndarray = field(init=False)
    motion: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        h, w = (int(v) for v in self.image_shape)
        self.images = np.zeros((0, h, w), np.uint8)
        self.T_world_probe = np.zeros((0, 4, 4))
        self.T_world_image = np.zeros((0, 4, 4))
        self.force_n = np.zeros(0)
        self.time_s = np.zeros(0)
        self.qpos = np.zeros((0, 7))
        self.in_contact = np.zeros(0, bool)
        self.motion = np.zeros(0, "<U5")

    def __len__(self) -> int:
        return len(self.time_s)

    def append(self, images, T_world_probe, T_world_image, force_n, time_s, qpos,
               in_contact, motion: str) -> None:
        """Add ``n`` frames (arrays as in the attributes)."""
        n = len(time_s)
        parts = {"images": np.asarray(images, np.uint8), "T_world_probe": T_world_probe,
                 "T_world_image": T_world_image, "force_n": force_n, "time_s": time_s,
                 "qpos": qpos, "in_contact": np.asarray(in_contact, bool),
                 "motion": np.full(n, motion, "<U5")}
        for name, value in parts.items():
            value = np.asarray(value)
            if len(value) != n:
                raise ValueError(f"{name} has {len(value)} rows for {n} frames")
            setattr(self, name, np.concatenate([getattr(self, name), value]))
