"""Incremental 3D compounding of 2D masks (or intensities) into a sparse voxel grid.

Each frame's non-zero pixels are mapped to world metres with their tracked pose and
written into a block-sparse grid, taking the maximum where frames overlap (the paper's
rule for the U-shape and Zig-Zag scans; for a Linear scan it equals direct insertion).
Only the 16^3-voxel blocks that receive a non-zero pixel are allocated, so memory
follows the imaged bone, not the body.

The grid is a fixed world lattice: voxel (i, j, k) has its centre at
``spacing_m * (i, j, k)`` in world metres, so frames added at any time line up. A
sample goes to its nearest voxel, ``floor(p / spacing_m + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

_BLOCK = 16  # voxels per block edge; 4 KiB of uint8 per block
_KEY_BITS = 21  # per axis in the packed block key: +-2^20 blocks is far beyond any body
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


@dataclass(frozen=True)
class Volume:
    """A dense, cropped voxel volume in the world frame.

    Attributes:
        values: (nx, ny, nz) uint8, axes along world x, y, z. Empty volumes have a
            zero-length axis.
        spacing_m: isotropic voxel size in metres.
        origin_m: (3,) world position (metres) of the centre of voxel (0, 0, 0).
    """

    values: np.ndarray
    spacing_m: float
    origin_m: np.ndarray

    @property
    def is_empty(self) -> bool:
        return self.values.size == 0 or not bool(self.values.any())

    def index_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """(..., 3) (fractional) voxel indices -> (..., 3) world metres."""
        return self.origin_m + self.spacing_m * np.asarray(ijk, dtype=np.float64)


def _validate_frames(masks: np.ndarray, T_world_image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    masks = np.asarray(masks)
    if masks.ndim == 2:
        masks = masks[None]
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got shape {masks.shape}")
    if masks.dtype == np.bool_:
        masks = masks.view(np.uint8)
    elif masks.dtype != np.uint8:
        raise ValueError(f"masks must be bool or uint8, got dtype {masks.dtype}")
    T = np.asarray(T_world_image, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if T.shape != (masks.shape[0], 4, 4):
        raise ValueError(
            f"T_world_image must be (N, 4, 4) with N = {masks.shape[0]} frames, got {T.shape}"
        )
    if not np.all(np.isfinite(T)):
        bad = np.unique(np.nonzero(~np.isfinite(T))[0])
        raise ValueError(f"T_world_image has non-finite entries in frames {bad.tolist()}")
    if not np.allclose(T[:, 3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError("T_world_image must be homogeneous transforms (last row 0, 0, 0, 1)")
    return masks, T


class Compounder:
    """Block-sparse max compounding of image-plane data into a world voxel grid.

    Args:
        spacing_m: voxel edge in metres (default 0.5 mm).
        slice_thickness_m: thickness (metres) each image plane fills along its normal
            (the elevation axis), so that consecutive frames of a sweep leave no gaps
            in the volume; set it to at least the frame spacing. Default 1 mm (a
            sweep at 20-30 mm/s and 30 frames/s; well inside the beam's elevation
            width).
        max_bytes: upper bound on the grid's memory; :meth:`add` raises ``MemoryError``
            beyond it rather than silently filling the machine.

    Pixels are supersampled in-plane when a pixel is larger than a voxel, so a frame
    never leaves holes in the grid.
    """

    def __init__(self, spacing_m: float = 5e-4, slice_thickness_m: float = 1e-3,
                 max_bytes: int = 1 << 30) -> None:
        if not np.isfinite(spacing_m) or spacing_m <= 0:
            raise ValueError(f"spacing_m must be positive, got {spacing_m}")
        if not np.isfinite(slice_thickness_m) or slice_thickness_m <= 0:
            raise ValueError(f"slice_thickness_m must be positive, got {slice_thickness_m}")
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.spacing_m = float(spacing_m)
        self.slice_thickness_m = float(slice_thickness_m)
        self.max_bytes = int(max_bytes)
        self._pool = np.zeros((64, _BLOCK, _BLOCK, _BLOCK), dtype=np.uint8)
        self._keys: dict[int, int] = {}
        self.n_frames = 0

    # ------------------------------------------------------------------ state
    @property
    def n_blocks(self) -> int:
        return len(self._keys)

    @property
    def nbytes(self) -> int:
        """Bytes held by the voxel pool (allocated capacity)."""
        return int(self._pool.nbytes)

    def reset(self) -> None:
        """Forget every frame (keeps the settings)."""
        self._pool = np.zeros((64, _BLOCK, _BLOCK, _BLOCK), dtype=np.uint8)
        self._keys = {}
        self.n_frames = 0

    # ------------------------------------------------------------------ adding
    def add(self, masks: np.ndarray, T_world_image: np.ndarray) -> None:
        """Compound frames into the grid (maximum on overlap).

        Args:
            masks: (N, H, W) bool or uint8 (or one (H, W) frame); rows = depth,
                columns = lateral. Zero pixels add nothing.
            T_world_image: (N, 4, 4) float, maps homogeneous image coordinates
                (col, row, 0, 1) to world metres.
        """
        masks, T = _validate_frames(masks, T_world_image)
        # Non-zero pixels in C order; a flat scan of a bool array is about ten times
        # faster than np.nonzero of the (N, H, W) uint8 one (same indices).
        f, r, c = np.unravel_index(np.flatnonzero(masks != 0), masks.shape)
        if f.size == 0:
            self.n_frames += masks.shape[0]
            return
        vals = masks[f, r, c]
        pts = self._sample_points(T, f, r.astype(np.float64), c.astype(np.float64))
        reps = pts.shape[1]
        # Nearest voxel with ties upward (not rint's ties-to-even), so samples one voxel
        # apart always land in adjacent voxels and a sweep leaves no stripes.
        ijk = np.floor(pts.reshape(-1, 3) / self.spacing_m + 0.5).astype(np.int64)
        self._write(ijk, np.repeat(vals, reps))
        self.n_frames += masks.shape[0]

    def _sample_points(self, T: np.ndarray, f: np.ndarray, r: np.ndarray,
                       c: np.ndarray) -> np.ndarray:
        """(P, S, 3) world points: S sub-samples per pixel covering its footprint."""
        col_ax = T[:, :3, 0]
        row_ax = T[:, :3, 1]
        normal = np.cross(col_ax, row_ax)
        norm = np.linalg.norm(normal, axis=1, keepdims=True)
        if np.any(norm < 1e-15):
            raise ValueError("T_world_image has degenerate image axes (zero pixel size)")
        normal /= norm
        # A pixel larger than a voxel is split so its whole footprint lands in the grid.
        # Sub-samples strictly closer than a voxel land in adjacent voxels whatever the
        # pose, so a frame (and a sweep of frames one thickness apart) has no holes.
        kc = int(np.linalg.norm(col_ax, axis=1).max() / self.spacing_m) + 1
        kr = int(np.linalg.norm(row_ax, axis=1).max() / self.spacing_m) + 1
        ke = int(self.slice_thickness_m / self.spacing_m) + 1
        oc = (np.arange(kc) + 0.5) / kc - 0.5
        orr = (np.arange(kr) + 0.5) / kr - 0.5
        oe = ((np.arange(ke) + 0.5) / ke - 0.5) * self.slice_thickness_m
        dc, dr, de = (a.ravel() for a in np.meshgrid(oc, orr, oe, indexing="ij"))
        base = col_ax[f] * c[:, None] + row_ax[f] * r[:, None] + T[f, :3, 3]
        return (base[:, None, :]
                + col_ax[f][:, None, :] * dc[None, :, None]
                + row_ax[f][:, None, :] * dr[None, :, None]
                + normal[f][:, None, :] * de[None, :, None])

    def _write(self, ijk: np.ndarray, vals: np.ndarray) -> None:
        block = np.floor_divide(ijk, _BLOCK)
        local = ijk - block * _BLOCK
        if np.any(np.abs(block) >= _KEY_OFFSET):
            raise ValueError("frames map outside the representable grid (pose in metres?)")
        b = block + _KEY_OFFSET
        key = (b[:, 0] << (2 * _KEY_BITS)) | (b[:, 1] << _KEY_BITS) | b[:, 2]
        ukeys, inverse = np.unique(key, return_inverse=True)
        ukeys_l = ukeys.tolist()
        n_new = sum(k not in self._keys for k in ukeys_l)
        self._reserve(len(self._keys) + n_new)  # may raise: before any state changes
        slots = np.empty(ukeys.size, dtype=np.int64)
        for n, k in enumerate(ukeys_l):
            slot = self._keys.get(k)
            if slot is None:
                slot = self._keys[k] = len(self._keys)
            slots[n] = slot
        flat = (slots[inverse] * _BLOCK**3 + local[:, 0] * _BLOCK**2
                + local[:, 1] * _BLOCK + local[:, 2])
        np.maximum.at(self._pool.reshape(-1), flat, vals)

    def _reserve(self, n_blocks: int) -> None:
        cap = self._pool.shape[0]
        if n_blocks <= cap:
            return
        new_cap = max(n_blocks, 2 * cap)
        if new_cap * _BLOCK**3 > self.max_bytes:
            new_cap = n_blocks
            if new_cap * _BLOCK**3 > self.max_bytes:
                raise MemoryError(
                    f"compounding grid needs {new_cap * _BLOCK**3} bytes, over max_bytes="
                    f"{self.max_bytes}; use a coarser spacing_m or a larger max_bytes")
        pool = np.zeros((new_cap, _BLOCK, _BLOCK, _BLOCK), dtype=np.uint8)
        pool[:cap] = self._pool
        self._pool = pool

    # ------------------------------------------------------------------ reading
    def block_origins(self) -> np.ndarray:
        """(B, 3) int64 voxel index of the first voxel of each allocated block."""
        if not self._keys:
            return np.zeros((0, 3), dtype=np.int64)
        keys = np.fromiter(self._keys.keys(), dtype=np.int64, count=len(self._keys))
        mask = (1 << _KEY_BITS) - 1
        b = np.stack([keys >> (2 * _KEY_BITS), (keys >> _KEY_BITS) & mask, keys & mask], axis=1)
        return (b - _KEY_OFFSET) * _BLOCK

    def volume(self) -> Volume:
        """The compounded grid as a dense :class:`Volume` cropped to its non-zero voxels.

        An empty grid gives a (0, 0, 0) volume.
        """
        empty = Volume(np.zeros((0, 0, 0), np.uint8), self.spacing_m, np.zeros(3))
        if not self._keys:
            return empty
        origins = self.block_origins()
        slots = np.fromiter(self._keys.values(), dtype=np.int64, count=len(self._keys))
        lo, hi = _nonzero_box(self._pool, slots, origins)
        if np.any(hi <= lo):
            return empty
        crop = np.zeros(tuple(hi - lo), dtype=np.uint8)
        _paste_blocks(self._pool, slots, origins - lo, crop)
        return Volume(crop, self.spacing_m, lo.astype(np.float64) * self.spacing_m)


@njit(cache=True, nogil=True)
def _nonzero_box(pool, slots, origins):
    """(lo, hi): (3,) int64 voxel indices bounding the non-zero voxels of the blocks
    ``pool[slots[b]]`` (16^3 each) whose first voxels are ``origins[b]``; hi <= lo
    when every voxel is zero. One pass over the blocks instead of three over a dense
    copy of their box."""
    lo = np.full(3, np.iinfo(np.int64).max, np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, np.int64)
    for b in range(len(slots)):
        block, o = pool[slots[b]], origins[b]
        for i in range(_BLOCK):
            for j in range(_BLOCK):
                for k in range(_BLOCK):
                    if block[i, j, k]:
                        lo[0], hi[0] = min(lo[0], o[0] + i), max(hi[0], o[0] + i + 1)
                        lo[1], hi[1] = min(lo[1], o[1] + j), max(hi[1], o[1] + j + 1)
                        lo[2], hi[2] = min(lo[2], o[2] + k), max(hi[2], o[2] + k + 1)
    return lo, hi


@njit(cache=True, nogil=True)
def _paste_blocks(pool, slots, offsets, out):
    """Copy block ``pool[slots[b]]`` into ``out`` with its first voxel at ``offsets[b]``;
    only the part inside ``out`` is written (the blocks do not overlap)."""
    for b in range(len(slots)):
        block, (x0, y0, z0) = pool[slots[b]], offsets[b]
        for i in range(max(0, -x0), min(_BLOCK, out.shape[0] - x0)):
            for j in range(max(0, -y0), min(_BLOCK, out.shape[1] - y0)):
                for k in range(max(0, -z0), min(_BLOCK, out.shape[2] - z0)):
                    out[x0 + i, y0 + j, z0 + k] = block[i, j, k]
