"""The paths of several policies over their patients' backs: does the path depend on the
patient?

    python -m agents.path_figure --population varied --patients 6 --out docs/agents_varied/paths.png

For each held-out patient (seeds from :data:`agents.evaluate.EVAL_SEED0`, the same as
``agents.evaluate``) one panel, seen from above (world x to the right, y cranial): the
lumbar bones projected onto the table (grey, L1-L5 labelled at their spinous tips),
the operator's start point, and the probe path of each policy (drawn 1.5 mm apart
across, where they overlap), a marker for each fan (triangle up: cranial, down:
caudal). The title names the patient's curve, depth and how far the start was palpated
off. Policies by default: Linear+fan, the greedy planner
and the shipped PPO policy, run through ``--perception`` with the evaluation's settings.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from agents.evaluate import EVAL_SEED0, NAMES, POLICY_FILE, build_eval, policy_meta
from agents.rollout import run_episode
from envs.core.io import save_figure
from envs.core.labels import LUMBAR
from envs.world.patients import SyntheticPatients
from envs.world.population import POPULATIONS, habitus_skin_to_lamina_m, scoliosis_draw

COLOURS = {"linear_fan": "tab:blue", "planner": "tab:green", "ppo": "tab:red",
           "linear": "tab:grey", "u_shape": "tab:olive", "zigzag": "tab:purple"}


def patient_title(key: str, population: str, offset: int) -> str:
    """One line on a patient: curve, drawn depth, palpation offset."""
    pop, seed = POPULATIONS[population], SyntheticPatients.seed_of(key)
    curve = scoliosis_draw(pop, seed)
    depth = habitus_skin_to_lamina_m(pop, seed)
    bits = [key]
    bits.append(f"Cobb {curve['cobb_deg']:.0f} {curve['convex']}" if curve else "straight")
    if depth is not None:
        bits.append(f"lamina {depth * 1e3:.0f} mm deep")
    bits.append({-1: "start 1 caudal", 0: "start right", 1: "start 1 cranial"}[offset])
    return ", ".join(bits)


def draw_patient(ax, patient, traces: dict[str, list], title: str) -> None:
    """One panel: bones from above, the start point, each policy's path and fans."""
    for name in (*LUMBAR, "S"):
        m = patient.spine.meshes.get(name)
        if m is None:
            continue
        v = np.asarray(m.vertices)[::7]
        ax.scatter(v[:, 0] * 1e3, v[:, 1] * 1e3, s=0.2, c="0.75", rasterized=True)
        tip = patient.spine.landmarks.get(f"{name}/spinous_tip")
        if tip is not None:
            ax.text(tip[0] * 1e3 + 30, tip[1] * 1e3, name, fontsize=7, va="center")
    for i, (name, tr) in enumerate(traces.items()):
        xy = np.array([t[:2] for t in tr]) * 1e3
        xy[:, 0] += 1.5 * (i - 0.5 * (len(traces) - 1))  # side by side where they overlap
        tilt = np.array([t[2] for t in tr])
        c = COLOURS.get(name, "k")
        ax.plot(xy[:, 0], xy[:, 1], "-", color=c, lw=1.2, label=NAMES.get(name, name))
        # a fan happens before its segment, at the previous point
        for k in np.flatnonzero(tilt[1:] != 0):
            ax.plot(*xy[k], "^" if tilt[k + 1] > 0 else "v", color=c, ms=6)
        ax.plot(*xy[0], "o", color="k", ms=4)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=7)
    ax.set_xlabel("x (mm, patient's right)", fontsize=7)
    ax.tick_params(labelsize=6)


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--population", choices=sorted(POPULATIONS), default="varied")
    p.add_argument("--patients", type=int, default=6)
    p.add_argument("--policy", type=Path, default=POLICY_FILE, help="PPO checkpoint (.zip)")
    p.add_argument("--perception", choices=("learned", "oracle"), default="learned")
    p.add_argument("--seed", type=int, default=0, help="reset seed, as agents.evaluate's")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    a = p.parse_args(argv)
    if a.patients < 1:
        p.error(f"--patients must be >= 1, got {a.patients}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    torch.set_num_threads(1)
    meta = policy_meta(a.policy)
    source = SyntheticPatients([EVAL_SEED0 + i for i in range(a.patients)],
                               population=a.population)
    env, policies = build_eval(source, a.perception, meta.get("env_kwargs", {}), (),
                               str(a.policy), True, planner=True)
    cols = min(3, a.patients)
    rows = int(np.ceil(a.patients / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 5.2 * rows), squeeze=False)
    for ax, key in zip(axes.ravel(), source.keys(), strict=False):
        traces, offset = {}, 0
        for name in ("linear_fan", "planner", "ppo"):
            tr: list = []
            row = run_episode(env, policies[name], patient=key, seed=a.seed,
                              start_protocol=meta.get("start_protocol", "linear"), trace=tr)
            traces[name], offset = tr, row["start_offset"]
            print(f"{key} {NAMES[name]:10s} CD {row['cd']:.2f} steps {row['steps']}",
                  flush=True)
        draw_patient(ax, env.unwrapped.patient, traces,
                     patient_title(key, a.population, offset))
    for ax in axes.ravel()[a.patients:]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Probe paths on {a.patients} held-out '{a.population}' patients "
                 f"({a.perception} perception); dot: start, triangles: fans", fontsize=9)
    fig.tight_layout()
    save_figure(fig, a.out, dpi=110)
    print(f"wrote {a.out}")
    return a.out


if __name__ == "__main__":
    main()
