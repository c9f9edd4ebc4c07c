"""Frames of the sweep environment's ``rgb_array`` render mode.

:func:`render_frame` draws one :class:`RenderView` (a robot posture and the B-mode frame
acquired there) of a reset :class:`envs.sweep.env.LumbarSweepEnv` as one uint8 RGB
frame. With ``S = env.config.render_size`` (px), ``(H, W) = env.config.map_shape`` and
``F`` the font size (:func:`font_px`, ``max(8, S // 20)``)::

    +----------+----------+------------+-------------+--------------+---------------+
    | B-mode   | 3D scene | coverage   | surface     | completion   | uncertainty   |  title row
    +----------+----------+------------+-------------+--------------+---------------+
    |          |          |            |             |              |               |
    |  S x S   |  S x S   |  S x MW    |  S x MW     |  S x MW      |  S x MW       |  S rows
    |          |          |            |             |              |               |
    +----------+----------+------------+-------------+--------------+---------------+
    | step k/N   reward +0.012   Q 0.345   path left 812 mm   ended: path_budget    |  status
    +-------------------------------------------------------------------------------+

- B-mode: the frame ``view.image`` (image pixels resized nearest to S x S; column =
  lateral, row = depth) with the completed shape (green) and the observed bone surface
  (red) that lie within :data:`PLANE_TOLERANCE_M` of its plane ``view.T_world_image``;
  a gray panel saying "no frame yet" while there is no frame.
- 3D scene: the robot at ``view.qpos`` over the translucent skin, the completed
  vertebrae as spheres and the scan region's outline on the skin (MuJoCo offscreen,
  world frame of DESIGN.md, metres), seen by :func:`scene_camera`, which frames the
  whole arm (base to probe) and the scan region.
- Maps: the agent's four top-down maps (``env.maps.observation()``, see
  :mod:`envs.sweep.maps`: row 0 cranial, column 0 the smallest world x) each enlarged
  nearest to ``S x MW`` with ``MW = round(S * W / H)`` (square cells); coverage in gray,
  both depth maps in viridis (deeper is yellower, the same scale), the uncertainty in
  plasma; 0 ("nothing") is drawn dark. A white cross with a black rim marks the probe
  position ``view.probe_xy``. Each map column is ``max(MW, widest label) + gap`` wide.
- Status: step ``k/max_steps``, the last step's reward (signed, 3 decimals), the
  quality ``Q`` (3 decimals), the path left (mm) and the end reason once the episode
  has ended, in fixed slots wrapped onto as many lines as the frame width needs.

Size: ``width = 2 S + 4 C`` with the map column ``C = max(MW, widest label + 6) +
max(2, S // 32)``; ``height = T + S + L (F + max(3, F // 3)) + 4`` with the title row
``T = F + max(3, F // 3) + 2`` and ``L`` the status lines (1 unless the frame is too
narrow for the widest status). At the defaults (S = 256, map 96 x 48) the frame is
294 x 1056. It depends on the config only (render_size, map_shape, max_steps,
path_budget_m), never on the episode: :func:`frame_shape` gives it and
:func:`frame_boxes` where each panel lies.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from envs.pipeline import completed_points
from envs.render.overlay import to_image
from envs.render.scene import Camera, RobotScene

#: Distance (m) from the image plane within which points are drawn on the B-mode.
PLANE_TOLERANCE_M = 2e-3
#: Completed points drawn as spheres in the 3D view.
SCENE_POINTS = 250
#: Opacity of the skin in the 3D view (the completed vertebrae lie under it).
SKIN_ALPHA = 0.35
_POINT = (0.004, (0.95, 0.95, 0.8, 1.0))  # radius (m), RGBA of a completed point
_REGION_RGBA, _REGION_LINE_PX = (0.2, 0.9, 1.0, 1.0), 2.0  # scan region outline
#: Colours (RGB) of the completed shape and the observed surface on the B-mode.
COMPLETED_RGB, OBSERVED_RGB = (40, 230, 80), (230, 40, 40)
#: Short labels of the four maps (channels of :data:`envs.sweep.maps.CHANNELS`).
MAP_LABELS = ("coverage", "surface", "completion", "uncertainty")
#: Matplotlib colour map per map channel (None: gray).
MAP_CMAPS = (None, "viridis", "viridis", "plasma")
_BG, _TITLE_BG, _EMPTY = (18, 18, 22), (32, 32, 38), (12, 12, 12)
_TEXT, _DIM, _END = (235, 235, 235), (150, 150, 160), (255, 170, 60)
_PLACEHOLDER = 96  # gray level of the B-mode panel before the first frame

#: Camera of the 3D view: seen from the patient's right and caudal, from above.
SCENE_AZIMUTH_DEG, SCENE_ELEVATION_DEG = 135.0, -40.0
#: Height (m) above the robot base that the view keeps in frame (the arm's elbow).
ARM_ENVELOPE_Z_M = 0.75
#: Extra room (m) around the framed points (link radii) and the image margin (share).
_FRAME_PAD_M, _FRAME_MARGIN = 0.08, 0.92


@dataclass(frozen=True)
class RenderView:
    """One moment to draw: the robot posture and the B-mode frame acquired there.

    Attributes:
        qpos: (nq,) robot joint positions (rad; ``env.last_qpos`` style).
        image: (H, W) uint8 B-mode, or None before the first frame.
        T_world_image: (4, 4) image pose (pixels -> world m), or None.
        probe_xy: (2,) probe position on the skin, world x-y (m).
    """

    qpos: np.ndarray
    image: np.ndarray | None
    T_world_image: np.ndarray | None
    probe_xy: np.ndarray

    @classmethod
    def from_env(cls, env) -> RenderView:
        """The env's latest state: last posture, last frame and probe position."""
        return cls(qpos=env.last_qpos, image=env.last_image,
                   T_world_image=env.last_T_world_image, probe_xy=env.xy)


# ---------------------------------------------------------------------- frame
def render_frame(env, view: RenderView) -> np.ndarray:
    """(h, w, 3) uint8 frame of ``view`` (layout in the module docstring); its shape
    is :func:`frame_shape` of the env's config."""
    size = int(env.config.render_size)
    panels = [bmode_panel(env, size, view), scene_panel(env, size, view),
              maps_panel(env, view, size)]
    titles = [bmode_title(env, size), title_cell([("3D scene", _TEXT)], size, size)]
    top = np.concatenate([np.concatenate(titles + [maps_titles(env, size)], axis=1),
                          np.concatenate(panels, axis=1)], axis=0)
    return np.ascontiguousarray(np.concatenate([top, status_strip(env, top.shape[1])]))


def frame_shape(config) -> tuple[int, int, int]:
    """(h, w, 3) of :func:`render_frame`'s frames for a :class:`SweepConfig`."""
    size = int(config.render_size)
    width = 2 * size + _maps_width(config.map_shape, size)
    lines = len(_status_slots(_status_templates(config), width, font_px(size)))
    return _title_h(size) + size + _status_h(lines, size), width, 3


def frame_boxes(config) -> dict[str, tuple[int, int, int, int]]:
    """Where each part lies in :func:`render_frame`'s frames: name -> (top, left,
    height, width) px. Names: ``"bmode"``, ``"scene"``, ``"maps"``, one per map label
    (:data:`MAP_LABELS`, the map itself without its column's margins), ``"status"``."""
    size, shape = int(config.render_size), config.map_shape
    top, (h, w, _) = _title_h(size), frame_shape(config)
    boxes = {"bmode": (top, 0, size, size), "scene": (top, size, size, size),
             "maps": (top, 2 * size, size, _maps_width(shape, size)),
             "status": (top + size, 0, h - top - size, w)}
    col_w, mw = _map_column(shape, size), _map_width(shape, size)
    for i, label in enumerate(MAP_LABELS):
        boxes[label] = (top, 2 * size + i * col_w + (col_w - mw) // 2, size, mw)
    return boxes


# ---------------------------------------------------------------------- text
def font_px(size: int) -> int:
    """Font size (px) of the labels and the status at panel size ``size``."""
    return max(8, int(size) // 20)


@lru_cache(maxsize=8)
def _font(px: int):
    try:
        return ImageFont.load_default(px)
    except (TypeError, ValueError, OSError):  # Pillow without FreeType: bitmap font
        return ImageFont.load_default()


def text_width(text: str, px: int) -> int:
    """Width (px) of ``text`` drawn at font size ``px``."""
    return int(np.ceil(_font(px).getlength(text)))


def _line_h(px: int) -> int:
    return px + max(3, px // 3)


def draw_text(rgb: np.ndarray, items, px: int) -> np.ndarray:
    """``rgb`` (h, w, 3) uint8 with ``items`` [(left, top, text, colour)] (px) drawn at
    font size ``px``; text beyond the image is clipped. Returns a new array."""
    img = Image.fromarray(np.ascontiguousarray(rgb))
    draw, font = ImageDraw.Draw(img), _font(px)
    for x, y, text, color in items:
        draw.text((x, y), text, fill=tuple(color), font=font)
    return np.asarray(img).copy()


def _run(parts, x: int, y: int, px: int) -> list:
    """Items of :func:`draw_text` for [(text, colour)] written one after the other."""
    items = []
    for text, color in parts:
        items.append((x, y, text, color))
        x += text_width(text, px)
    return items


def title_cell(parts, width: int, size: int, x: int = 3) -> np.ndarray:
    """(title height, width, 3) label cell with ``parts`` [(text, colour)] written from
    ``x`` (px); clipped to the cell."""
    cell = np.full((_title_h(size), int(width), 3), _TITLE_BG, np.uint8)
    return draw_text(cell, _run(parts, x, 2, font_px(size)), font_px(size))


def _title_h(size: int) -> int:
    return _line_h(font_px(size)) + 2


# ---------------------------------------------------------------------- B-mode
def _resize_nearest(img: np.ndarray, height: int, width: int | None = None) -> np.ndarray:
    width = height if width is None else width
    h, w = img.shape[:2]
    rows = np.minimum((np.arange(height) * h) // height, h - 1)
    cols = np.minimum((np.arange(width) * w) // width, w - 1)
    return img[rows][:, cols]


def bmode_overlay(env, image: np.ndarray, T_world_image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: ``image`` with the completed shape (green) and the observed
    surface (red) within :data:`PLANE_TOLERANCE_M` of its plane drawn on it."""
    shape = image.shape[:2]
    rgb = np.repeat(np.asarray(image, np.uint8)[..., None], 3, axis=2)
    layers = [(env.points_m, OBSERVED_RGB)]
    if env.estimate.levels:
        layers.insert(0, (completed_points(env.estimate)[0], COMPLETED_RGB))
    for pts, color in layers:
        if len(pts) == 0:
            continue
        c = to_image(T_world_image, pts)
        near = np.abs(c[:, 2]) < PLANE_TOLERANCE_M
        col, row = np.rint(c[near, 0]).astype(int), np.rint(c[near, 1]).astype(int)
        ok = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
        rgb[row[ok], col[ok]] = color
    return rgb


def bmode_panel(env, size: int, view: RenderView) -> np.ndarray:
    """(size, size, 3) uint8: the frame of ``view`` with the shapes in its plane; a gray
    "no frame yet" panel while ``view.image`` is None."""
    image, T = view.image, view.T_world_image
    if image is None:
        return _placeholder(size, "no frame yet")
    rgb = (bmode_overlay(env, image, T) if T is not None
           else np.repeat(np.asarray(image, np.uint8)[..., None], 3, axis=2))
    return np.ascontiguousarray(_resize_nearest(rgb, size))


def _placeholder(size: int, text: str) -> np.ndarray:
    """(size, size, 3) gray panel with ``text`` centred."""
    px = font_px(size)
    x = max(0, (size - text_width(text, px)) // 2)
    panel = np.full((size, size, 3), _PLACEHOLDER, np.uint8)
    return draw_text(panel, [(x, (size - px) // 2, text, _TEXT)], px)


def bmode_title(env, size: int) -> np.ndarray:
    """The B-mode panel's title with the colour key of its overlay."""
    return title_cell([("B-mode ", _TEXT), ("completed ", COMPLETED_RGB),
                       ("observed", OBSERVED_RGB)], size, size)


# ---------------------------------------------------------------------- 3D scene
def scene_camera(env, probe_xy=None, arm_m: np.ndarray | None = None) -> Camera:
    """The 3D view's camera: framing the scan region, the robot base with the space
    above it up to :data:`ARM_ENVELOPE_Z_M`, the probe and, when given, the (K, 3)
    world points ``arm_m`` (the arm's bodies at the drawn posture).

    The orbit angles are fixed (:data:`SCENE_AZIMUTH_DEG`, :data:`SCENE_ELEVATION_DEG`);
    ``lookat`` centres the image of the fixed points (region corners at table and skin
    height, the base column, the probe column), so the camera stays put over an
    episode; the distance is the least that keeps every point, padded by link radii,
    inside the field of view (the arm's bodies only push it back when they leave the
    fixed points' frame)."""
    region = np.asarray(env.patient.region_m, np.float64)
    xy = np.asarray(env.xy if probe_xy is None else probe_xy, np.float64)
    base = np.asarray(env.robot.T_world_base, np.float64)[:3, 3]
    skin_z = float(getattr(env, "z_ref_m", base[2] + 0.2))
    pts = [[x, y, z] for x in region[:, 0] for y in region[:, 1] for z in (0.0, skin_z)]
    pts += [base, base + [0.0, 0.0, ARM_ENVELOPE_Z_M], [*xy, skin_z + 0.2]]
    pts = np.asarray(pts, np.float64)
    fovy = float(env.robot.model.vis.global_.fovy)
    lookat, distance = _fit_camera(pts, 0.5 * (pts.min(0) + pts.max(0)),
                                   SCENE_AZIMUTH_DEG, SCENE_ELEVATION_DEG, fovy)
    if arm_m is not None and len(arm_m):  # the arm beyond the fixed points: back off
        axes = _camera_axes(SCENE_AZIMUTH_DEG, SCENE_ELEVATION_DEG)
        arm = np.asarray(arm_m, np.float64).reshape(-1, 3)
        distance = max(distance, _fit_distance(arm, lookat, axes, fovy))
    return Camera(lookat=tuple(float(v) for v in lookat), distance=distance,
                  azimuth=SCENE_AZIMUTH_DEG, elevation=SCENE_ELEVATION_DEG)


def _camera_axes(azimuth: float, elevation: float) -> np.ndarray:
    """(3, 3) rows: forward, right and up unit vectors of an orbit camera (world)."""
    az, el = np.radians(azimuth), np.radians(elevation)
    fwd = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return np.stack([fwd, right, np.cross(right, fwd)])


def _fit_distance(pts: np.ndarray, lookat: np.ndarray, axes: np.ndarray,
                  fovy_deg: float) -> float:
    """Least orbit distance (m) at which every (N, 3) point, padded by
    :data:`_FRAME_PAD_M`, lies inside the (square) field of view."""
    q = (pts - lookat) @ axes.T  # forward, right, up coordinates
    t = np.tan(np.radians(fovy_deg) / 2.0) * _FRAME_MARGIN
    # A point at depth (d + forward) is in view when |right| + pad <= t * depth.
    need = (np.abs(q[:, 1:]) + _FRAME_PAD_M).max(axis=1) / t - q[:, 0]
    return float(max(need.max(), 0.2))


def _fit_camera(pts: np.ndarray, lookat: np.ndarray, azimuth: float, elevation: float,
                fovy_deg: float, rounds: int = 3) -> tuple[np.ndarray, float]:
    """(lookat, distance) that frame the (N, 3) points: ``lookat`` moved across the
    view so that their image is centred, then the least distance that holds them."""
    axes = _camera_axes(azimuth, elevation)
    t = np.tan(np.radians(fovy_deg) / 2.0)
    lookat = np.asarray(lookat, np.float64)
    for _ in range(rounds):
        d = _fit_distance(pts, lookat, axes, fovy_deg)
        q = (pts - lookat) @ axes.T
        uv = q[:, 1:] / (t * (d + q[:, 0:1]))  # image coordinates in [-1, 1]
        mid = 0.5 * (uv.min(0) + uv.max(0))
        lookat = lookat + t * d * (mid[0] * axes[1] + mid[1] * axes[2])
    return lookat, _fit_distance(pts, lookat, axes, fovy_deg)


def _scene(env, size: int) -> RobotScene:
    """The env's cached :class:`RobotScene` (``env._renderer``), made again when the
    patient's robot model or the panel size changes; ``env.close()`` closes it."""
    scene = env._renderer
    model = env.robot.model
    if scene is None or scene.model is not model or scene.renderer.width != size \
            or scene.renderer.height != size:
        if scene is not None:
            scene.close()
            env._renderer = None
        env._renderer = RobotScene(model, size, size, Camera((0.0, 0.0, 0.0), 1.0, 0.0, 0.0))
    return env._renderer


def _region_outline(env) -> np.ndarray:
    """(K, 3) world points of the scan region's border, 2 mm over the skin (empty when
    the phantom has no skin height field)."""
    (x0, y0), (x1, y1) = np.asarray(env.patient.region_m, np.float64)
    n = 24
    xs = np.r_[np.linspace(x0, x1, n), np.full(n, x1), np.linspace(x1, x0, n), np.full(n, x0)]
    ys = np.r_[np.full(n, y0), np.linspace(y0, y1, n), np.full(n, y1), np.linspace(y1, y0, n)]
    xy = np.column_stack([xs, ys])
    try:
        z = env.patient.phantom.surface_height(xy)
    except (AttributeError, ValueError):
        return np.zeros((0, 3))
    return np.column_stack([xy, np.asarray(z, np.float64) + 2e-3])


def scene_panel(env, size: int, view: RenderView) -> np.ndarray:
    """(size, size, 3) uint8: the robot at the posture of ``view`` over the translucent
    skin, with the completed vertebrae and the scan region's outline, seen by
    :func:`scene_camera`."""
    scene = _scene(env, size)
    scene.pose(view.qpos)
    arm = scene.data.xpos[1:].copy()  # every body but the world
    scene.set_camera(scene_camera(env, view.probe_xy, arm))
    spheres = []
    if env.estimate.levels:
        pts = completed_points(env.estimate)[0]
        spheres.append((pts[:: max(1, len(pts) // SCENE_POINTS)], *_POINT))
    outline = _region_outline(env)
    lines = [(outline, _REGION_RGBA, _REGION_LINE_PX)] if len(outline) else []
    # The completed vertebrae lie under the skin: draw it translucent (colour only, so
    # the physics of the shared model is untouched).
    return scene.render(view.qpos, spheres=spheres, polylines=lines, skin_alpha=SKIN_ALPHA)


# ---------------------------------------------------------------------- maps
def _map_width(map_shape, size: int) -> int:
    h, w = (int(v) for v in map_shape)
    return max(1, int(round(size * w / h)))


def _map_column(map_shape, size: int) -> int:
    """Width (px) of one map's column: the map or its widest label, plus a gap."""
    label = max(text_width(s, font_px(size)) for s in MAP_LABELS) + 6
    return max(_map_width(map_shape, size), label) + max(2, size // 32)


def _maps_width(map_shape, size: int) -> int:
    return len(MAP_LABELS) * _map_column(map_shape, size)


@lru_cache(maxsize=8)
def _lut(cmap: str | None) -> np.ndarray:
    """(256, 3) uint8 colours of the codes 0..255; code 0 (nothing) is dark."""
    if cmap is None:
        lut = np.repeat(np.linspace(70, 235, 256)[:, None], 3, axis=1)
    else:
        import matplotlib

        lut = matplotlib.colormaps[cmap](np.linspace(0.0, 1.0, 256))[:, :3] * 255
    lut = np.rint(lut).astype(np.uint8)
    lut[0] = _EMPTY
    return lut


def colorize_map(channel: np.ndarray, index: int) -> np.ndarray:
    """(H, W, 3) uint8 colours of one (H, W) uint8 map of channel ``index``."""
    return _lut(MAP_CMAPS[index])[np.asarray(channel, np.uint8)]


def probe_pixel(env, probe_xy, map_shape, height: int, width: int) -> tuple[int, int]:
    """(row, col) panel pixel of world x-y ``probe_xy`` on a map drawn ``height x
    width`` px, by the convention of :class:`envs.sweep.maps.ScanMaps` (row 0 the
    cranial edge, largest y; column 0 the smallest x); clamped to the map."""
    region = np.asarray(env.patient.region_m, np.float64)
    f = (np.asarray(probe_xy, np.float64) - region[0]) / (region[1] - region[0])
    col = int(np.floor(f[0] * width))
    row = int(np.floor((1.0 - f[1]) * height))
    return min(max(row, 0), height - 1), min(max(col, 0), width - 1)


def _mark(rgb: np.ndarray, row: int, col: int, arm: int) -> None:
    """Draw a white cross with a black rim centred at (row, col), in place."""
    h, w = rgb.shape[:2]
    for color, grow in (((0, 0, 0), 1), ((255, 255, 255), 0)):
        r0, r1 = max(row - arm - grow, 0), min(row + arm + grow + 1, h)
        c0, c1 = max(col - arm - grow, 0), min(col + arm + grow + 1, w)
        rgb[r0:r1, max(col - grow, 0):col + grow + 1] = color
        rgb[max(row - grow, 0):row + grow + 1, c0:c1] = color


def maps_panel(env, view: RenderView, size: int) -> np.ndarray:
    """(size, 4 x map column, 3) uint8: the four maps side by side, enlarged nearest,
    colour-mapped, with the probe position marked."""
    maps = env.maps.observation()
    mh, mw = size, _map_width(maps.shape[1:], size)
    col_w = _map_column(maps.shape[1:], size)
    panel = np.full((size, len(MAP_LABELS) * col_w, 3), _BG, np.uint8)
    row, col = probe_pixel(env, view.probe_xy, maps.shape[1:], mh, mw)
    arm = max(2, size // 40)
    for i, channel in enumerate(maps):
        rgb = _resize_nearest(colorize_map(channel, i), mh, mw)
        _mark(rgb, row, col, arm)
        x = i * col_w + (col_w - mw) // 2
        panel[:, x:x + mw] = rgb
    return panel


def maps_titles(env, size: int) -> np.ndarray:
    """The maps' title row: one label centred over each map column."""
    col_w = _map_column(env.config.map_shape, size)
    px = font_px(size)
    return np.concatenate([title_cell([(s, _TEXT)], col_w, size,
                                      max(0, (col_w - text_width(s, px)) // 2))
                           for s in MAP_LABELS], axis=1)


# ---------------------------------------------------------------------- status
def status_fields(env) -> list[tuple[str, tuple]]:
    """[(text, colour)] of the status: step, last reward, quality, path left, end."""
    reward = float(getattr(env, "last_reward", 0.0)) if env.steps else 0.0
    left_mm = max(0.0, float(env.budget_m) - float(env.path_m)) * 1e3
    fields = [(f"step {env.steps}/{env.config.max_steps}", _TEXT),
              (f"reward {reward:+.3f}", _TEXT), (f"Q {float(env.quality):.3f}", _TEXT),
              (f"path left {left_mm:.0f} mm", _TEXT)]
    end = env.end_reason
    fields.append((f"ended: {end}", _END) if end is not None else ("running", _DIM))
    return fields


def _status_templates(config) -> list[str]:
    """The widest text each status slot holds for ``config``."""
    n = int(config.max_steps)
    budget_mm = float(config.path_budget_m) * 1e3
    return [f"step {n}/{n}", "reward -9.999", "Q 0.000",
            f"path left {budget_mm:.0f} mm", "ended: contact_lost"]


def _status_slots(templates: list[str], width: int, px: int) -> list[list[int]]:
    """Lines of slot x positions (px): the slots of ``templates`` placed left to right,
    a new line when the next would pass ``width`` (a line holds at least one)."""
    gap = 2 * px
    lines, x = [[]], 4
    for text in templates:
        w = text_width(text, px)
        if lines[-1] and x + w > width:
            lines.append([])
            x = 4
        lines[-1].append(x)
        x += w + gap
    return lines


def _status_h(lines: int, size: int) -> int:
    return lines * _line_h(font_px(size)) + 4


def status_strip(env, width: int) -> np.ndarray:
    """(status height, width, 3) uint8 strip of :func:`status_fields` in fixed slots."""
    size = int(env.config.render_size)
    px = font_px(size)
    slots = _status_slots(_status_templates(env.config), width, px)
    strip = np.full((_status_h(len(slots), size), width, 3), _BG, np.uint8)
    xy = [(x, 2 + k * _line_h(px)) for k, line in enumerate(slots) for x in line]
    items = [(x, y, text, color) for (x, y), (text, color)
             in zip(xy, status_fields(env), strict=True)]
    return draw_text(strip, items, px)
