"""The sweep env's rendered frame (:mod:`envs.sweep.render`): a fixed size, the maps
drawn where the agent's maps say (probe marked by the maps' convention), the status
strip following the env, and a view without a B-mode frame."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envs.sweep.env import LumbarSweepEnv
from envs.sweep.render import (
    MAP_LABELS,
    RenderView,
    frame_boxes,
    frame_shape,
    probe_pixel,
    render_frame,
    status_strip,
)

SIZE = 96

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def crop(frame: np.ndarray, box) -> np.ndarray:
    top, left, h, w = box
    return frame[top:top + h, left:left + w]


@pytest.fixture(scope="module")
def episode():
    """A Linear scan: the env after one step, with the frames and maps at reset and
    after the step (the env is shared: tests that change it put it back)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    env = LumbarSweepEnv(patients="synthetic", perception="oracle", render_mode="rgb_array",
                         render_size=SIZE, max_steps=8)
    env.reset(seed=0, options={"protocol": "linear"})
    out = {"env": env, "frame0": render_frame(env, RenderView.from_env(env)),
           "maps0": env.maps.observation(), "xy0": env.xy.copy()}
    env.step(env.scripted_actions()[0])
    out.update(frame1=render_frame(env, RenderView.from_env(env)),
               maps1=env.maps.observation())
    torch.set_num_threads(n)
    yield out
    env.close()


def test_frame_shape_is_fixed(episode):
    env, f0, f1 = episode["env"], episode["frame0"], episode["frame1"]
    assert f0.dtype == f1.dtype == np.uint8
    assert f0.shape == f1.shape == frame_shape(env.config)
    assert f0.shape[1] > 2 * SIZE  # B-mode, 3D view and the maps
    boxes = frame_boxes(env.config)
    assert boxes["status"][0] + boxes["status"][2] == f0.shape[0]
    assert boxes["maps"][1] + boxes["maps"][3] == f0.shape[1]
    # The end of the episode (a longer status) keeps the shape.
    env.end_reason = "contact_lost"
    try:
        assert render_frame(env, RenderView.from_env(env)).shape == f0.shape
    finally:
        env.end_reason = None


def test_coverage_map_drawn_cell_by_cell(episode):
    env, f0, f1, cov = episode["env"], episode["frame0"], episode["frame1"], \
        episode["maps1"][0]
    assert not episode["maps0"][0].any() and cov.any() and not cov.all()
    box = frame_boxes(env.config)["coverage"]
    before, after = crop(f0, box).astype(int), crop(f1, box).astype(int)
    assert before.shape == after.shape == (SIZE, box[3], 3)
    # Sample each map cell at its centre, away from the probe marker.
    h, w = cov.shape
    rows = ((np.arange(h) + 0.5) * box[2] / h).astype(int)
    cols = ((np.arange(w) + 0.5) * box[3] / w).astype(int)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    far = np.ones(cov.shape, bool)
    for xy in (episode["xy0"], env.xy):  # the probe's marks at reset and now
        pr, pc = probe_pixel(env, xy, cov.shape, box[2], box[3])
        far &= (np.abs(rr - pr) > SIZE // 20 + 2) | (np.abs(cc - pc) > SIZE // 20 + 2)
    lum = after[rr, cc].mean(axis=-1)
    assert lum[(cov == 255) & far].min() > 150  # covered cells bright
    assert lum[(cov == 0) & far].max() < 40  # the rest dark, as before the step
    assert before[rr, cc].mean(axis=-1)[far].max() < 40


def test_probe_marked_in_its_map_cell(episode):
    env, f1 = episode["env"], episode["frame1"]
    shape = env.config.map_shape
    row, col, inside = env.maps.cells(env.xy)
    assert inside[0]
    boxes = frame_boxes(env.config)
    for label in MAP_LABELS:
        top, left, h, w = boxes[label]
        white = np.all(crop(f1, boxes[label]) == 255, axis=-1)
        r, c = np.argwhere(white).mean(axis=0)  # the cross's centre
        # The cross lies in the cell ScanMaps puts the probe in (row 0 cranial).
        assert int(r * shape[0] / h) == row[0] and int(c * shape[1] / w) == col[0], label


def test_status_strip_follows_steps(episode):
    env = episode["env"]
    width = episode["frame1"].shape[1]
    strips = []
    steps = env.steps
    try:
        for k in (3, 4):
            env.steps = k
            strips.append(status_strip(env, width))
    finally:
        env.steps = steps
    a, b = (s.astype(int) for s in strips)
    assert a.shape == b.shape
    diff = np.abs(a - b).sum(axis=(0, 2))
    changed = np.flatnonzero(diff)
    assert len(changed) > 0
    # Only the step slot (at the left) changes; the reward and the rest stay.
    assert changed.max() < width // 4
    top = frame_boxes(env.config)["status"][0]
    assert np.abs(episode["frame0"][top:].astype(int) - episode["frame1"][top:]).sum() > 0


def test_view_without_image_shows_a_placeholder(episode):
    env, f1 = episode["env"], episode["frame1"]
    view = RenderView(qpos=env.last_qpos, image=None, T_world_image=None, probe_xy=env.xy)
    frame = render_frame(env, view)
    assert frame.shape == f1.shape
    bmode = crop(frame, frame_boxes(env.config)["bmode"])
    assert np.median(bmode) > 40  # gray, not black
    assert (bmode != np.median(bmode)).any()  # with its text
    assert not np.array_equal(bmode, crop(f1, frame_boxes(env.config)["bmode"]))


def test_panels_drawn_from_the_view(episode):
    env, f1 = episode["env"], episode["frame1"]
    boxes = frame_boxes(env.config)
    flipped = RenderView(qpos=env.last_qpos, image=255 - env.last_image,
                         T_world_image=env.last_T_world_image, probe_xy=env.xy)
    bent = RenderView(qpos=env.last_qpos + 0.3, image=env.last_image,
                      T_world_image=env.last_T_world_image, probe_xy=env.xy)
    a, b = render_frame(env, flipped), render_frame(env, bent)
    assert not np.array_equal(crop(a, boxes["bmode"]), crop(f1, boxes["bmode"]))
    assert np.array_equal(crop(a, boxes["scene"]), crop(f1, boxes["scene"]))
    assert np.array_equal(crop(b, boxes["bmode"]), crop(f1, boxes["bmode"]))
    assert not np.array_equal(crop(b, boxes["scene"]), crop(f1, boxes["scene"]))
