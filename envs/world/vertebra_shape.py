"""Signed-distance model of one lumbar vertebra and of the sacrum.

Geometry is built in the vertebra's local frame, in millimetres (the anatomy tables
are in mm; :mod:`envs.world.anatomy` converts to world metres): origin at the centre of the
body, x lateral (same sense as world x, the patient's right), y along the body axis
(cranial), z posterior. ``b = depth / 2`` is the posterior wall of the body.

A vertebra is the smooth union of a body (kidney-shaped section, concave waist,
wedged and slightly concave endplates), two pedicles, two laminae meeting at the
midline, a spinous process, two transverse processes and four articular processes.
The articular processes of a joint are clipped by the joint plane that the two
neighbours share: that fixes the facet angle and leaves a joint space between them.
The result is an :mod:`envs.world.sdf` program (one row per part).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.world import sdf

BLEND_MM = 2.5  #: smooth-union radius between parts
#: how far the blend of the two laminae fills the front of their midline junction (mm,
#: measured); the laminae are set back by it so the canal keeps its sampled depth
LAMINA_FILL_MM = 0.8
FACET_GAP_MM = 1.5  #: joint space left between a superior and an inferior facet


@dataclass
class Joint:
    """A facet joint seen from one vertebra (local mm).

    ``center`` (3,) and unit ``normal`` (3,) pointing from the inferior articular
    process (upper vertebra, medial-posterior) to the superior one (lower vertebra).
    """

    center: np.ndarray
    normal: np.ndarray


def _box_of(points, pad) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return pts.min(0) - pad, pts.max(0) + pad


def _facet_row(joint: Joint, superior: bool, anchor: np.ndarray, dims: dict) -> np.ndarray:
    """The articular process on one side of ``joint`` (``superior``: the lower
    vertebra's process, lateral-anterior of the joint plane)."""
    n = joint.normal / np.linalg.norm(joint.normal)
    t = np.cross([0.0, 1.0, 0.0], n)
    t /= np.linalg.norm(t)
    y = np.cross(n, t)
    half_thick = dims["thick"] / 2.0
    side = 1.0 if superior else -1.0
    centre = joint.center + side * n * (half_thick - 1.5)
    radii = (half_thick, dims["height"] / 2.0, dims["width"] / 2.0)
    params = [*sdf.ellipsoid_params(centre, np.stack([n, y, t]), radii), *anchor, *centre,
              dims["stalk"], *joint.center, *n, side, FACET_GAP_MM / 2.0]
    ext = max(radii) + 1.0
    lo, hi = _box_of([centre - ext, centre + ext, anchor - dims["stalk"],
                      anchor + dims["stalk"]], 0.5)
    return sdf.part_row(sdf.FACET, params, lo, hi, BLEND_MM)


def body_row(W: float, D: float, Ha: float, Hp: float, waist: float = 0.07,
             concavity: float = 1.2, rounding: float = 1.5) -> np.ndarray:
    """Vertebral body: endplate width ``W``, depth ``D``, anterior / posterior heights (mm)."""
    b = D / 2.0
    # The section is an ellipse cut flat behind (the posterior wall); its centre sits
    # behind the origin so that the cut leaves the kidney shape of a lumbar body.
    be = 1.2 * b
    z0 = be - b
    a = W / 2.0 / np.sqrt(1.0 - (z0 / be) ** 2)
    hmax = max(Ha, Hp) / 2.0
    return sdf.part_row(sdf.BODY, [a, be, z0, b, D, Ha, Hp, waist, concavity, rounding],
                        [-a - 1, -hmax - 1, -b - 1], [a + 1, hmax + 1, b + 1], BLEND_MM)


def arch_geometry(P: dict) -> dict:
    """Key points of the posterior arch (local mm) from the level parameters ``P``."""
    b = P["D"] / 2.0
    g: dict = {"b": b}
    g["ped_y"] = P["Hp"] / 2.0 - P["PH"] / 2.0 - 0.5
    lam_top = P["Hp"] / 2.0 - 1.0
    lam_bot = -P["Hp"] / 2.0 - 5.0
    g["lam_y"] = 0.5 * (lam_top + lam_bot)
    g["lam_hv"] = 0.5 * (lam_top - lam_bot)
    t = P["lam_t"]
    jz = b + P["Lp"]
    # Midline meeting point of the laminae: its anterior face is the back of the canal.
    cd = P["CD"] + LAMINA_FILL_MM
    mz = b + cd + t / 2.0
    for _ in range(3):
        jx = P["CW"] / 2.0 + 0.45 * P["PW"]
        theta = np.arctan2(mz - jz, jx)
        mz = b + cd + (t / 2.0) / np.cos(theta)
    g["mid_z"] = mz
    g["canal_post"] = np.array([0.0, g["lam_y"] + 2.0, b + P["CD"]])
    tau = np.deg2rad(P["sp_tilt"])
    g["sp_dir"] = np.array([0.0, -np.sin(tau), np.cos(tau)])
    g["sp_tip"] = g["canal_post"] + P["SPL"] * g["sp_dir"]
    g["lamina_center"] = np.array([0.0, g["lam_y"] + 2.0, b + P["CD"] + t])
    g["tp_y"] = g["ped_y"] + 1.5
    return g


def vertebra_program(P: dict, joint_up: dict[int, Joint] | None,
                     joint_down: dict[int, Joint] | None) -> tuple[np.ndarray, dict]:
    """Program (local mm) of one lumbar vertebra, and its key points.

    Args:
        P: level parameters (mm / degrees): W, D, Ha, Hp, CW, CD, PW, PW_l, PW_r, PH,
            Lp, lam_t, TP_l, TP_r (half spans), SPL, SPH, sp_tilt, tp_back, tp_rise,
            tp_stout (bool, L5), facet_h, facet_w.
        joint_up: side (+1 / -1) -> joint with the vertebra above (this vertebra's
            superior articular processes); ``joint_down``: with the one below.
    """
    g = arch_geometry(P)
    b = g["b"]
    rows = [body_row(P["W"], P["D"], P["Ha"], P["Hp"])]
    keys: dict = {"tp": {}, "canal_post": g["canal_post"], "sp_tip": g["sp_tip"],
                  "lamina_center": g["lamina_center"]}
    for s in (1, -1):
        PW = P["PW_r"] if s > 0 else P["PW_l"]
        xc = s * (P["CW"] / 2.0 + PW / 2.0)
        yc, hy, hx = g["ped_y"], P["PH"] / 2.0, PW / 2.0
        z0, z1 = b - 5.0, b + P["Lp"] + 1.0
        ped = [xc, yc, hx, hy, 0.5 * (z0 + z1), 0.5 * (z1 - z0), 1.5]
        rows.append(sdf.part_row(sdf.ELLCYL, ped,
                                 [xc - hx - 0.5, yc - hy - 0.5, z0 - 0.5],
                                 [xc + hx + 0.5, yc + hy + 0.5, z1 + 0.5], BLEND_MM))
        # Lamina: from the back of the pedicle to the midline, a little past it.
        J = np.array([s * (P["CW"] / 2.0 + 0.45 * PW + 1.5), g["lam_y"], b + P["Lp"] - 1.0])
        M = np.array([0.0, g["lam_y"], g["mid_z"]])
        M2 = M + 2.0 * (M - J) / np.linalg.norm(M - J)
        hv, hw = g["lam_hv"], P["lam_t"] / 2.0
        lo, hi = _box_of([J, M2], max(hv, hw) + 0.5)
        rows.append(sdf.part_row(sdf.SLAB, sdf.slab_params(J, M2, (0, 1, 0), (hv, hv), (hw, hw),
                                                           2.0), lo, hi, BLEND_MM))
        # Transverse process (L5: stout, springing from pedicle and body).
        half_span = P["TP_r"] if s > 0 else P["TP_l"]
        if P.get("tp_stout"):
            A = np.array([s * (P["CW"] / 2.0 + 0.5 * PW), g["tp_y"] - 1.0, b + 1.0])
            hv_tp, hw_tp = (8.0, 6.0), (5.0, 4.0)
        else:
            A = np.array([s * (P["CW"] / 2.0 + 0.8 * PW), g["tp_y"], b + 0.55 * P["Lp"]])
            hv_tp, hw_tp = (6.5, 4.5), (3.5, 2.5)
        reach = half_span - abs(A[0]) - 0.5
        B = A + np.array([s * reach, P["tp_rise"], reach * np.tan(np.deg2rad(P["tp_back"]))])
        lo, hi = _box_of([A, B], max(hv_tp + hw_tp) + 0.5)
        rows.append(sdf.part_row(sdf.SLAB, sdf.slab_params(A, B, (0, 1, 0), hv_tp, hw_tp, 2.0),
                                 lo, hi, BLEND_MM))
        keys["tp"][s] = B + np.array([s * 0.5, 0.0, 0.0])
        facet = {"thick": 8.0, "height": P["facet_h"], "width": P["facet_w"], "stalk": 4.0}
        if joint_up is not None:
            anchor = np.array([s * (P["CW"] / 2.0 + PW / 2.0), g["ped_y"] + 2.0, b + P["Lp"]])
            rows.append(_facet_row(joint_up[s], True, anchor, facet))
        if joint_down is not None:
            anchor = np.array([s * (P["CW"] / 2.0) * 0.75, -P["Hp"] / 2.0 - 2.0,
                               b + P["CD"] + 0.5 * P["lam_t"]])
            rows.append(_facet_row(joint_down[s], False, anchor, {**facet, "stalk": 3.5}))
    # Spinous process: a caudally tilted hatchet ending in a rounded tip at sp_tip.
    root = np.array([0.0, g["lam_y"] + 2.0, g["mid_z"] - 1.0])
    d = g["sp_dir"]
    ru = 6.0
    tip_c = g["sp_tip"] - ru * d
    up = np.array([0.0, d[2], -d[1]])
    hv_tip = P["SPH"] / 2.0
    params = [*sdf.slab_params(root, tip_c, up, (7.0, hv_tip), (2.8, 3.5), 2.5),
              *sdf.ellipsoid_params(tip_c, np.stack([d, up, np.cross(d, up)]),
                                    (ru, hv_tip, 3.8))]
    lo, hi = _box_of([root, g["sp_tip"], tip_c + up * hv_tip, tip_c - up * hv_tip], 4.5)
    rows.append(sdf.part_row(sdf.SPINOUS, params, lo, hi, BLEND_MM))
    return np.stack(rows), keys


def sacrum_program(P: dict, joint_up: dict[int, Joint]) -> tuple[np.ndarray, dict]:
    """Program (local mm, S1 body frame) of the sacrum (S1-S3), and its key points.

    ``P``: W, D, H (S1 body), CW, CD (canal at S1), length (along the sacral axis
    below the S1 centre), ala (lateral reach of the alae), facet_h, facet_w.
    """
    W, D, H, L = P["W"], P["D"], P["H"], P["length"]
    b = D / 2.0
    top = H / 2.0
    rows = [body_row(W, D, H, H, waist=0.03)]
    # Fused sacral mass: wide and thick at S1, tapering caudally.
    A = np.array([0.0, top - 6.0, 11.0])
    B = np.array([0.0, -L, 18.0])
    half_x = (P["ala"] - 8.0, 16.0)
    lo, hi = _box_of([A, B], 0.0)
    rows.append(sdf.part_row(sdf.SLAB, sdf.slab_params(A, B, (0, 0, 1), (26.0, 9.0), half_x, 5.0),
                             lo - np.array([P["ala"], 8, 28]), hi + np.array([P["ala"], 8, 28]),
                             BLEND_MM))
    for s in (1, -1):
        c = np.array([s * (P["ala"] - 18.0), top - 10.0, 3.0])
        ala = sdf.ellipsoid_params(c, np.eye(3), (19.0, 11.0, 17.0))
        rows.append(sdf.part_row(sdf.ELLIPSOID, ala, c - 20.0, c + 20.0, 4.0))
        anchor = np.array([s * (P["CW"] / 2.0 + 6.0), top - 4.0, b + 8.0])
        facet = {"thick": 9.0, "height": P["facet_h"], "width": P["facet_w"], "stalk": 5.0}
        rows.append(_facet_row(joint_up[s], True, anchor, facet))
    crest_a = np.array([0.0, top - 10.0, 11.0 + 26.0])
    crest_b = np.array([0.0, -L + 18.0, 18.0 + 12.0])
    lo, hi = _box_of([crest_a, crest_b], 7.0)
    rows.append(sdf.part_row(sdf.SLAB, sdf.slab_params(crest_a, crest_b, (0.3, 0, 1), (6.0, 4.0),
                                                       (3.0, 2.5), 2.0), lo, hi, BLEND_MM))
    # Sacral canal: a tunnel open at the top (continuing L5's canal) and below.
    canal_a = np.array([0.0, top + 25.0, b + P["CD"] / 2.0 + 0.5])
    canal_b = np.array([0.0, -L - 15.0, 18.0 + 3.0])
    lo, hi = _box_of([canal_a, canal_b], max(P["CW"], P["CD"]) / 2.0 + 1.0)
    rows.append(sdf.part_row(sdf.SLAB, sdf.slab_params(canal_a, canal_b, (0, 0, 1),
                                                       (P["CD"] / 2.0, 4.0), (P["CW"] / 2.0, 6.0),
                                                       3.0), lo, hi, 1.5, op=sdf.SUBTRACT))
    keys = {"top": np.array([0.0, top, 0.0]), "crest": crest_a + np.array([0.0, 0.0, 6.0])}
    return np.stack(rows), keys
