"""Bone segmentation of B-mode frames with the shipped U-Net, and its metrics and loss.

``BoneSegmenter.pretrained().predict(images) -> masks``: (N, H, W) uint8 frames (rows =
depth, columns = lateral) to (N, H, W) bool bone masks.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from envs.core.inference import CompiledNet
from envs.core.io import WEIGHTS_DIR, load_network, module_from_checkpoint, save_weights
from perception.unet import UNet

WEIGHTS_NAME = "bone_unet"
WEIGHTS_FILE = WEIGHTS_DIR / f"{WEIGHTS_NAME}.pt"
REBUILD_COMMAND = "python -m perception.train.segmentation"


def _as_frames(images: np.ndarray) -> np.ndarray:
    images = np.asarray(images)
    if images.ndim == 2:
        images = images[None]
    if images.ndim != 3:
        raise ValueError(f"images must be (N, H, W), got shape {images.shape}")
    if images.dtype != np.uint8:
        raise ValueError(f"images must be uint8 B-mode frames, got dtype {images.dtype}")
    if images.shape[1] < 1 or images.shape[2] < 1:
        raise ValueError(f"images must have positive height and width, got {images.shape}")
    return images


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class BoneSegmenter:
    """U-Net bone segmentation of B-mode frames.

    Args:
        model: the network (a fresh :class:`~perception.unet.UNet` when None); it is
            snapshotted for inference at construction, so build a new segmenter after
            training it further.
        threshold: probability above which a pixel is bone.
        batch_size: frames per forward pass.
        device: torch device (CUDA when present, else CPU, when None).
        backend: inference backend, ``"auto"``, ``"openvino"`` or ``"torch"``
            (:class:`envs.core.inference.CompiledNet`; None: its default).
        precision: arithmetic of the OpenVINO backend: ``"f32"`` or ``"bf16"`` (taken
            only where the CPU computes bfloat16 natively, else float32); None:
            ``ROBOUS_PRECISION``'s, else ``"f32"``. bf16 is 1.5x faster on one core with
            the bone probability within ~0.02, but the scan's scores do not stay the same
            to printing precision (docs/results.md, 2026-12-25).
    """

    def __init__(self, model: UNet | None = None, threshold: float = 0.5, batch_size: int = 16,
                 device: str | torch.device | None = None, backend: str | None = None,
                 precision: str | None = None) -> None:
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.device = torch.device(device) if device is not None else default_device()
        self.model = (model or UNet()).eval()
        # Folded batch norm, in channels-last layout (torch's fastest on the CPU); compiled
        # by OpenVINO on the CPU (envs.core.inference).
        fused = self.model.fused().to(self.device).to(memory_format=torch.channels_last)
        self._net = CompiledNet(
            fused, (torch.zeros(2, 1, 64, 64),), dynamic=[(0, 2, 3)], backend=backend,
            torch_forward=lambda x: fused(x.contiguous(memory_format=torch.channels_last)),
            precision=precision)
        self.threshold = float(threshold)
        self.batch_size = int(batch_size)

    @classmethod
    def pretrained(cls, path: Path | str | None = None, **kwargs: Any) -> BoneSegmenter:
        """The shipped segmenter (``weights/bone_unet.pt``).

        Raises :class:`envs.core.io.WeightsError` naming the file and the command that
        rebuilds it when the file is missing or corrupt.
        """
        path = Path(path) if path is not None else WEIGHTS_FILE
        model, ckpt = load_network(path, partial(module_from_checkpoint, UNet), REBUILD_COMMAND)
        threshold = float(ckpt.get("threshold", 0.5))
        kwargs.setdefault("threshold", threshold)
        return cls(model, **kwargs)

    def save(self, path: Path | str, **extra: Any) -> None:
        """Write the checkpoint (config, weights, threshold, ``extra``) atomically."""
        state = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
        save_weights({"config": self.model.config, "state_dict": state,
                      "threshold": self.threshold, **extra}, path)

    @torch.inference_mode()
    def predict_proba(self, images: np.ndarray) -> np.ndarray:
        """(N, H, W) uint8 frames -> (N, H, W) float32 bone probabilities."""
        frames = _as_frames(images)
        n, h, w = frames.shape
        m = self.model.multiple
        ph, pw = (-h) % m, (-w) % m
        out = np.empty((n, h, w), dtype=np.float32)
        for s in range(0, n, self.batch_size):
            x = torch.from_numpy(frames[s:s + self.batch_size]).to(self.device)
            x = (x.float() / 255.0)[:, None]
            if ph or pw:
                x = F.pad(x, (0, pw, 0, ph))
            logits = torch.from_numpy(self._net(x)[0])
            out[s:s + len(logits)] = torch.sigmoid(logits[:, 0, :h, :w]).numpy()
        return out

    def predict(self, images: np.ndarray) -> np.ndarray:
        """(N, H, W) uint8 frames (or one (H, W) frame) -> (N, H, W) bool bone masks."""
        return self.predict_proba(images) > self.threshold


def dice_bce_loss(logits: torch.Tensor, target: torch.Tensor, bce_weight: float = 0.5,
                  eps: float = 1.0) -> torch.Tensor:
    """Soft Dice (per image, then averaged) plus weighted BCE.

    The Dice term keeps thin, rare bone lines from being drowned by the background;
    BCE gives well-scaled gradients early in training. Shapes (B, 1, H, W).
    """
    prob = torch.sigmoid(logits)
    dims = (1, 2, 3)
    inter = (prob * target).sum(dims)
    dice = (2 * inter + eps) / (prob.sum(dims) + target.sum(dims) + eps)
    bce = F.binary_cross_entropy_with_logits(logits, target)
    return (1 - dice).mean() + bce_weight * bce


def dice_score(pred: np.ndarray, truth: np.ndarray) -> float:
    """Dice of two boolean masks of equal shape (1.0 when both are empty)."""
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    if pred.shape != truth.shape:
        raise ValueError(f"pred and truth shapes differ: {pred.shape} vs {truth.shape}")
    total = pred.sum() + truth.sum()
    return 1.0 if total == 0 else float(2 * np.logical_and(pred, truth).sum() / total)


def _boundary(mask: np.ndarray) -> np.ndarray:
    return mask & ~ndimage.binary_erosion(mask, border_value=0)


def mean_surface_distance(pred: np.ndarray, truth: np.ndarray,
                          spacing: tuple[float, float] = (1.0, 1.0)) -> float:
    """Symmetric mean distance between the boundaries of two 2D masks.

    Args:
        pred, truth: (H, W) bool masks.
        spacing: (row, column) pixel size; the result is in its unit (metres for
            ``CurvilinearProbe`` pixel sizes).

    Returns:
        The mean over both boundaries of the distance to the other one; 0.0 when both
        masks are empty, ``inf`` when only one is.
    """
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    if pred.shape != truth.shape or pred.ndim != 2:
        raise ValueError(f"pred and truth must be equal (H, W) masks, got {pred.shape}, "
                         f"{truth.shape}")
    bp, bt = _boundary(pred), _boundary(truth)
    if not bp.any() and not bt.any():
        return 0.0
    if not bp.any() or not bt.any():
        return float("inf")
    dt_t = ndimage.distance_transform_edt(~bt, sampling=spacing)
    dt_p = ndimage.distance_transform_edt(~bp, sampling=spacing)
    return float(np.concatenate([dt_t[bp], dt_p[bt]]).mean())
