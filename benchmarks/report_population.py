"""How a patient population varies, measured on the built patients:
``python -m benchmarks.report_population``.

For seeds 0..N-1 of a population (envs.world.population, default ``varied``): the
lumbar curve measured on the built body frames (Cobb angle between the L1 and L5
cranial axes in the coronal plane, the apex's lateral deviation from the line through
the L1 and L5 body centres, the apex's axial rotation against the same seed without
the curve), the skin-to-lamina depth at L3 and the skin-to-flavum depth at L3-4 on the
phantom, the lumbar length (L1 to L5 body centres plus half their heights), lordosis
and sacral slope; and the palpation offsets the env would draw. Writes
``<out>/report_population.json`` and, with ``--doc``, a Markdown report.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import DEFAULT_OUT, write_report
from envs.core.io import atomic_path
from envs.core.labels import LUMBAR
from envs.world.anatomy import sample_spine
from envs.world.phantom import Phantom
from envs.world.population import POPULATIONS, interspace_offset


def coronal_tilt_deg(spine, name: str) -> float:
    """Tilt (deg) of ``name``'s cranial body axis in the coronal plane (+: to the left)."""
    y = spine.params["frames"][name][:3, 1]
    return float(np.degrees(np.arctan2(-y[0], y[1])))


def axial_angle_deg(spine, name: str) -> float:
    """Axial angle (deg) of ``name``'s posterior body axis about the world's vertical
    through it: + turns the posterior side to the right (the body to the left)."""
    z = spine.params["frames"][name][:3, 2]
    return float(np.degrees(np.arctan2(z[0], np.hypot(z[1], z[2]))))


def curve_figures(curved, straight) -> dict:
    """Cobb (deg), apical deviation (mm) and apical rotation (deg) of ``curved``
    measured against ``straight`` (the same seed without the curve)."""
    apex = curved.params["scoliosis"]["apex"]
    cobb = ((coronal_tilt_deg(curved, "L5") - coronal_tilt_deg(curved, "L1"))
            - (coronal_tilt_deg(straight, "L5") - coronal_tilt_deg(straight, "L1")))
    c = {n: curved.landmarks[f"{n}/body_center"] for n in LUMBAR}
    t = (c[apex][1] - c["L5"][1]) / (c["L1"][1] - c["L5"][1])
    line_x = c["L5"][0] + t * (c["L1"][0] - c["L5"][0])
    return {"cobb_deg": abs(cobb), "apex_deviation_mm": abs(c[apex][0] - line_x) * 1e3,
            "apex_rotation_deg": abs(axial_angle_deg(curved, apex)
                                     - axial_angle_deg(straight, apex))}


def lumbar_length_mm(spine) -> float:
    """L1 to L5 body centres along their chain plus half of each end's height (mm)."""
    c = [spine.landmarks[f"{n}/body_center"] for n in LUMBAR]
    chain = sum(np.linalg.norm(b - a) for a, b in zip(c[:-1], c[1:], strict=True)) * 1e3
    lv = spine.params["levels"]
    return float(chain + 0.25 * (lv["L1"]["Ha"] + lv["L1"]["Hp"] + lv["L5"]["Ha"]
                                 + lv["L5"]["Hp"]))


def _summary(v) -> dict:
    x = np.asarray(v, dtype=float)
    if not len(x):
        return {"n": 0}
    return {"n": int(len(x)), "mean": float(x.mean()), "sd": float(x.std()),
            "p5": float(np.percentile(x, 5)), "p95": float(np.percentile(x, 95)),
            "min": float(x.min()), "max": float(x.max())}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--population", choices=sorted(POPULATIONS), default="varied")
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--spacing-mm", type=float, default=2.0,
                   help="mesh lattice and phantom voxel size (mm)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--doc", type=Path, default=None, help="also write a Markdown report")
    a = p.parse_args(argv)
    if a.seeds < 1:
        p.error(f"--seeds must be >= 1, got {a.seeds}")
    pop = POPULATIONS[a.population]
    h = a.spacing_mm * 1e-3
    t0 = time.perf_counter()
    curves, lam, flav, length, lordosis, slope = [], [], [], [], [], []
    for seed in range(a.seeds):
        spine = sample_spine(seed, spacing_m=h, population=pop)
        if "scoliosis" in spine.params:
            curves.append({**curve_figures(spine, sample_spine(seed, spacing_m=h)),
                           "drawn_cobb_deg": spine.params["scoliosis"]["cobb_deg"]})
        ph = Phantom.from_spine(spine, kind="patient", spacing_m=h)
        lam.append(ph.skin_to_lamina_m("L3") * 1e3)
        flav.append(ph.skin_to_flavum_m("L3", "L4") * 1e3)
        length.append(lumbar_length_mm(spine))
        lordosis.append(spine.params["lordosis_deg"])
        slope.append(spine.params["sacral_slope_deg"])
    rng = np.random.default_rng(0)
    offs = np.array([interspace_offset(pop, rng) for _ in range(10000)])
    figures = {
        "population": pop.name, "seeds": a.seeds, "spacing_mm": a.spacing_mm,
        "scoliotic_fraction": len(curves) / a.seeds,
        "cobb_deg": _summary([c["cobb_deg"] for c in curves]),
        "cobb_minus_drawn_deg": _summary([c["cobb_deg"] - c["drawn_cobb_deg"] for c in curves]),
        "apex_deviation_mm": _summary([c["apex_deviation_mm"] for c in curves]),
        "apex_rotation_deg": _summary([c["apex_rotation_deg"] for c in curves]),
        "skin_to_lamina_L3_mm": _summary(lam), "skin_to_flavum_L3_L4_mm": _summary(flav),
        "lumbar_length_mm": _summary(length), "lordosis_deg": _summary(lordosis),
        "sacral_slope_deg": _summary(slope),
        "operator_error_mm": pop.operator_error_m * 1e3,
        "start_offset_fractions": {str(k): float((offs == k).mean()) for k in (-1, 0, 1)},
        "seconds": time.perf_counter() - t0,
    }
    path = write_report("report_population", figures, a.out)
    lines = _markdown(figures, a)
    print("\n".join(lines))
    print(f"wrote {path} in {figures['seconds']:.0f} s")
    if a.doc is not None:
        with atomic_path(a.doc) as tmp:
            Path(tmp).write_text("\n".join(lines) + "\n")
    return figures


def _markdown(f: dict, a) -> list[str]:
    def row(name, key, ref):
        s = f[key]
        if not s.get("n"):
            return f"| {name} | - | - | {ref} |"
        return (f"| {name} | {s['mean']:.1f} +- {s['sd']:.1f} | {s['p5']:.1f} - {s['p95']:.1f} "
                f"({s['min']:.1f} - {s['max']:.1f}) | {ref} |")

    off = f["start_offset_fractions"]
    return [
        f"# The `{f['population']}` patient population, measured", "",
        f"`python -m benchmarks.report_population --population {f['population']} "
        f"--seeds {f['seeds']}` ({f['spacing_mm']:g} mm meshes and voxels, "
        f"{f['seconds'] / 60:.0f} min): measured on the built spines and phantoms.", "",
        f"Scoliotic: {f['scoliotic_fraction'] * 100:.0f} % of {f['seeds']} patients.", "",
        "| figure | mean +- SD | 5-95 % (min - max) | published |", "|---|---|---|---|",
        row("Cobb angle, scoliotic (deg)", "cobb_deg",
            "drawn 10-30; lumbar Cobb >= 10 is scoliosis (FACTS.md section 8)"),
        row("measured minus drawn Cobb (deg)", "cobb_minus_drawn_deg", "-"),
        row("apex lateral deviation (mm)", "apex_deviation_mm", "-"),
        row("apex axial rotation (deg)", "apex_rotation_deg",
            "grows with lateral deviation (Stokes 1989)"),
        row("skin to lamina, L3 (mm)", "skin_to_lamina_L3_mm", "habitus 30-80 (issue)"),
        row("skin to flavum, L3-4 (mm)", "skin_to_flavum_L3_L4_mm",
            "4-5 cm average, 3-8 cm, grows with BMI (FACTS.md sections 4, 8)"),
        row("lumbar length L1-L5 (mm)", "lumbar_length_mm", "-"),
        row("lordosis L1-S1, lying (deg)", "lordosis_deg", "37 +- 13 (FACTS.md section 4)"),
        row("sacral slope (deg)", "sacral_slope_deg", "24-55 (FACTS.md section 4)"), "",
        f"Operator: {f['operator_error_mm']:.0f} mm placement error per axis; start palpated "
        f"one interspace caudal {off['-1'] * 100:.0f} %, right {off['0'] * 100:.0f} %, cranial "
        f"{off['1'] * 100:.0f} % (Broadbent et al. 2000: right in 29 %, higher than assumed "
        "in 51 %).", ""]


if __name__ == "__main__":
    main()
