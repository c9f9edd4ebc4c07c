"""A crude procedural lumbar spine made of primitive unions, for tests and fallbacks.

Each vertebra is the union of an elliptic body, two pedicles, a lamina, a spinous
process tilted caudally, two transverse processes and four articular processes, with
dimensions drawn around FACTS.md section 4. It is far simpler than
``envs.world.anatomy.sample_spine`` but has the features that matter to ray casting: a
posterior arch that shadows the body, neighbours that overlap in the cranio-caudal
direction, and per-level size changes.

World frame (metres): x to the patient's right, y cranial, z posterior; the L3 body
centre sits at x = y = 0, z = ``BODY_Z_M``.
"""

from __future__ import annotations

import numpy as np
import trimesh

from envs.core.labels import LUMBAR
from envs.world.anatomy import Spine

BODY_Z_M = 0.11
LEVELS = LUMBAR  #: the levels the network completes (envs.core.labels.LUMBAR)
#: Mean sizes per level in mm: body width, body depth, body height, canal width,
#: canal depth, transverse-process tip-to-tip, spinous-process length.
_SIZES_MM = {
    "L1": (40, 31, 26, 21, 17, 74, 36),
    "L2": (42, 33, 26, 22, 17, 89, 39),
    "L3": (45, 34, 26, 23, 16, 97, 43),
    "L4": (47, 35, 25, 24, 16, 97, 37),
    "L5": (49, 35, 25, 26, 16, 97, 32),
}
_DISC_MM = (10.0, 11.6, 12.5, 13.8)


def _box(extent_mm, center_mm, rot=None) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=np.asarray(extent_mm, dtype=float) / 1000.0)
    if rot is not None:
        m.apply_transform(rot)
    m.apply_translation(np.asarray(center_mm, dtype=float) / 1000.0)
    return m


def _cyl(radius_mm, length_mm, axis: str, center_mm, scale=(1.0, 1.0, 1.0)) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius_mm / 1000.0, height=length_mm / 1000.0,
                                  sections=24)
    m.apply_scale(scale)
    if axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    elif axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    m.apply_translation(np.asarray(center_mm, dtype=float) / 1000.0)
    return m


def toy_vertebra(sizes_mm, rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """One vertebra in its local frame (origin at the body centre), metres.

    Returns the watertight mesh and its landmarks (local metres).
    """
    bw, bd, bh, cw, cdp, tp, sp = (s * rng.normal(1.0, 0.05) for s in sizes_mm)
    ped_w = 9.0 * rng.normal(1.0, 0.08)
    back = bd / 2  # posterior wall of the body (z, mm)
    lam_z = back + cdp + 3.0
    ped_x = cw / 2 + ped_w / 2
    parts = [
        _cyl(1.0, bh, "y", (0, 0, 0), scale=(bw / 2, bd / 2, 1.0)),
        _cyl(ped_w / 2, cdp + 6, "z", (ped_x, 2, back + cdp / 2)),
        _cyl(ped_w / 2, cdp + 6, "z", (-ped_x, 2, back + cdp / 2)),
        _box((2 * ped_x + ped_w * 0.6, 18, 6), (0, 0, lam_z)),
    ]
    tilt = np.deg2rad(rng.uniform(15, 30))
    rot = trimesh.transformations.rotation_matrix(tilt, [1, 0, 0])
    direction = np.array([0.0, -np.sin(tilt), np.cos(tilt)])
    sp_center = np.array([0, 0, lam_z]) + direction * (sp / 2)
    parts.append(_box((6, 12, sp), sp_center, rot))
    tp_len = tp / 2 - ped_x
    tp_z = back + 0.6 * cdp
    for s in (1, -1):
        parts.append(_box((tp_len + 4, 9, 6), (s * (ped_x + tp_len / 2), 3, tp_z)))
        for dy in (9.0, -9.0):
            parts.append(_cyl(4.0, 12, "y", (s * (cw / 2 + 2), dy, lam_z - 1)))
    mesh = trimesh.boolean.union(parts, engine="manifold")
    sp_tip = np.array([0, 0, lam_z]) + direction * sp
    lm = {
        "body_center": np.zeros(3),
        "spinous_tip": sp_tip / 1000.0,
        "lamina_center": np.array([0, 0, lam_z + 3]) / 1000.0,
        "tp_right": np.array([tp / 2, 3, tp_z]) / 1000.0,
        "tp_left": np.array([-tp / 2, 3, tp_z]) / 1000.0,
        "facet_right": np.array([cw / 2 + 2, -9, lam_z - 1]) / 1000.0,
        "facet_left": np.array([-(cw / 2 + 2), -9, lam_z - 1]) / 1000.0,
    }
    return mesh, {"height_mm": bh, **lm}


def toy_spine(seed: int, lordosis_deg: float | None = None) -> Spine:
    """A five-level toy lumbar spine (L1-L5) in world metres, L3 body at the origin in x, y.

    Args:
        seed: random seed of the sizes and the curvature.
        lordosis_deg: total L1-L5 lordosis (degrees); drawn when None.
    """
    if not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    lordosis = np.deg2rad(rng.uniform(15, 40) if lordosis_deg is None else lordosis_deg)
    local = {lv: toy_vertebra(_SIZES_MM[lv], rng) for lv in LEVELS}
    # Stack caudally from L1 along y, bending about world x to follow the lordosis.
    y = 0.0
    centers = {}
    for i, lv in enumerate(LEVELS):
        centers[lv] = y
        if i < len(LEVELS) - 1:
            nxt = LEVELS[i + 1]
            y -= (local[lv][1]["height_mm"] / 2 + _DISC_MM[i] * rng.normal(1.0, 0.05)
                  + local[nxt][1]["height_mm"] / 2) / 1000.0
    shift = centers["L3"]
    meshes, landmarks = {}, {}
    for i, lv in enumerate(LEVELS):
        yc = centers[lv] - shift
        angle = lordosis * (i - 2) / 4.0  # flexion about x, zero at L3
        # Lordosis: the mid-lumbar bodies lie deepest (most anterior) when prone.
        zc = BODY_Z_M + 0.5 * np.tan(lordosis / 2) * abs(yc) * (abs(yc) / 0.08)
        T = trimesh.transformations.rotation_matrix(-angle, [1, 0, 0])
        T[:3, 3] = (0.0, yc, zc)
        mesh, lm = local[lv]
        mesh = mesh.copy()
        mesh.apply_transform(T)
        meshes[lv] = mesh
        for name, p in lm.items():
            if name != "height_mm":
                landmarks[f"{lv}/{name}"] = (T @ np.r_[p, 1.0])[:3]
    return Spine(meshes=meshes, landmarks=landmarks, seed=int(seed),
                 params={"generator": "completion.synthetic.toy_spine",
                         "lordosis_deg": float(np.rad2deg(lordosis))})
