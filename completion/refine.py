"""Patient-specific refinement: fine-tune the completion network on one patient's CT.

As in the paper, ultrasound-consistent partial surfaces are simulated from the patient's
CT by ray casting (random Linear / U / Zig-Zag-like sweeps over the back), paired with
the complete vertebra surfaces from the same CT, and the pretrained network is trained
on them for a few more epochs.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
import trimesh
from torch.utils.data import DataLoader

from completion.dataset import LEVELS, PairDataset, make_pairs
from completion.model import ShapeCompleter, loss_terms
from envs.core.labels import LEVEL_LABELS
from envs.world.phantom import Phantom


def meshes_from_labels(phantom: Phantom, levels=LEVELS) -> dict[str, trimesh.Trimesh]:
    """Watertight world-metre surface of each level's label by marching cubes."""
    from skimage.measure import marching_cubes

    out = {}
    for lv in levels:
        mask = phantom.labels == LEVEL_LABELS[lv]
        if not mask.any():
            continue
        padded = np.pad(mask, 1).astype(np.float32)
        verts, faces, _, _ = marching_cubes(padded, 0.5, spacing=(phantom.spacing_m,) * 3)
        verts = verts - phantom.spacing_m + phantom.origin_m  # undo the pad
        mesh = trimesh.Trimesh(verts, faces[:, ::-1], process=True)
        mesh.fix_normals()
        out[lv] = mesh
    return out


def patient_geometry(patient) -> tuple[dict, dict, trimesh.Trimesh | None]:
    """(bone meshes incl. neighbours, landmarks, back surface) of a patient.

    ``patient`` is a :class:`Phantom` (its ``spine`` meshes when present, else marching
    cubes of the label volume) or a path to a VerSe label NIfTI.
    """
    if isinstance(patient, (str, Path)):
        if not Path(patient).exists():
            raise ValueError(f"patient file {patient} does not exist")
        if not hasattr(Phantom, "from_nifti"):
            raise ValueError("reading a NIfTI needs envs.world.phantom.Phantom.from_nifti")
        patient = Phantom.from_nifti(patient)
    if not isinstance(patient, Phantom):
        raise ValueError(f"patient must be a Phantom or a NIfTI path, got {type(patient).__name__}")
    if patient.spine is not None:
        meshes, landmarks = dict(patient.spine.meshes), dict(patient.spine.landmarks)
    else:
        meshes = meshes_from_labels(patient, tuple(LEVEL_LABELS))
        landmarks = {}
    if not any(lv in meshes for lv in LEVELS):
        raise ValueError("the patient has no lumbar vertebra (L1-L5) to refine on")
    return meshes, landmarks, patient.back_surface


def finetune_patient(model: ShapeCompleter, patient, epochs: int = 10, views: int = 8,
                     lr: float = 1e-4, batch: int = 4, kl_weight: float = 1e-3,
                     seed: int = 0, pairs: dict | None = None) -> ShapeCompleter:
    """A copy of ``model`` fine-tuned for ``epochs`` on ray-cast pairs of ``patient``.

    Args:
        model: the pretrained network (left unchanged).
        patient: :class:`Phantom` or VerSe label NIfTI path (see :func:`patient_geometry`).
        epochs: passes over the patient's pairs (the paper uses 10).
        views: simulated sweeps, each giving one pair per seen lumbar level.
        lr, batch, kl_weight: as in training (paper: Adam, lr 1e-4, batch 4).
        seed: seeds the sweeps and the shuffling.
        pairs: pairs already made with :func:`completion.dataset.make_pairs` (skips
            simulation).
    """
    if not isinstance(model, ShapeCompleter):
        raise ValueError(f"model must be a ShapeCompleter, got {type(model).__name__}")
    if epochs < 1 or views < 1 or batch < 1 or not lr > 0:
        raise ValueError(f"bad settings epochs={epochs}, views={views}, batch={batch}, lr={lr}")
    if pairs is None:
        meshes, landmarks, back = patient_geometry(patient)
        levels = tuple(lv for lv in LEVELS if lv in meshes)
        pairs = make_pairs(meshes, landmarks, np.random.default_rng([seed, 11]), views,
                           model.config.n_in, back_surface=back, levels=levels)
    ds = PairDataset.from_arrays(pairs, truth_points=2048, mirror=False)
    ds.attach_templates(model)
    gen = torch.Generator().manual_seed(seed)
    loader = DataLoader(ds, batch_size=min(batch, len(ds)), shuffle=True, generator=gen)
    refined = copy.deepcopy(model).train()
    opt = torch.optim.Adam(refined.parameters(), lr=lr)
    torch.manual_seed(seed)
    for _ in range(epochs):
        for partial, complete, level, template in loader:
            loss = loss_terms(refined, partial, complete, level, template, kl_weight)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return refined.eval()
