"""Seeded scatterer texture fixed to the tissue, for speckle that moves with the patient.

A real B-mode speckle pattern is the coherent sum of the echoes of sub-resolution
scatterers inside the resolution cell; it belongs to the tissue, so two frames a
millimetre apart in elevation see nearly the same pattern, and frames a centimetre
apart see an unrelated one. The texture here is a periodic 3-D grid of complex
Gaussian scatterer amplitudes sampled in world coordinates (sparse tissues keep only
the cells of largest power, see :mod:`envs.world.ultrasound`).

The elevation beam integrates scatterers over a few millimetres across the image
plane. Rather than summing many elevation planes per sample, the texture is blurred
along its own y axis by the elevation beam profile, and each frame is read through a
rotation about the world z axis that turns the probe's elevation direction onto that
axis. Frames of one sweep share their yaw, so they read one world-fixed texture.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

#: Offset (a multiple of every power-of-two period up to 2^16 cells) that makes
#: truncation towards zero act as floor for the negative cell coordinates.
CELL_OFFSET = float(1 << 16)


@dataclass(frozen=True)
class SpeckleTexture:
    """A periodic scatterer texture.

    Attributes:
        seed: random seed; the same seed gives the same texture everywhere.
        cell_m: texture cell size (metres), below the axial resolution.
        n_cells: cells per axis (a power of two); the period is ``n_cells * cell_m``.
        elevation_sigma_m: standard deviation (metres) of the Gaussian elevation beam
            profile; sets how fast speckle decorrelates across the image plane.
    """

    seed: int = 0
    cell_m: float = 0.4e-3
    n_cells: int = 128
    elevation_sigma_m: float = 1.5e-3

    def __post_init__(self) -> None:
        if not self.cell_m > 0:
            raise ValueError(f"cell_m must be positive, got {self.cell_m}")
        n = self.n_cells
        if n < 8 or n & (n - 1):
            raise ValueError(f"n_cells must be a power of two >= 8, got {n}")
        if not self.elevation_sigma_m >= 0:
            raise ValueError(f"elevation_sigma_m must be >= 0, got {self.elevation_sigma_m}")

    @property
    def period_m(self) -> float:
        return self.n_cells * self.cell_m

    def values(self) -> np.ndarray:
        """(n^3, 2) float16 cell table ``[re, im]`` in x-major order (cell (i, j, k) at
        row ``(i * n + j) * n + k``): complex amplitude with E|re + i im|^2 = 1."""
        return _texture(int(self.seed), self.n_cells, self.elevation_sigma_m / self.cell_m)

    def table(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """(n^3,) int32 tensor on ``device``, each element the two float16 of one cell,
        so one 4-byte gather reads a cell (cached per device)."""
        return _texture_tensor(self, str(device))


@lru_cache(maxsize=4)
def _texture(seed: int, n: int, sigma_cells: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.zeros((n, n, n, 2), dtype=np.float16)
    for c in range(2):
        field = rng.standard_normal((n, n, n), dtype=np.float32)
        if sigma_cells > 0:
            field = gaussian_filter1d(field, sigma_cells, axis=1, mode="wrap")
        field *= np.float32(np.sqrt(0.5)) / field.std()  # re and im share unit power
        out[..., c] = field
    out = out.reshape(-1, 2)
    out.flags.writeable = False
    return out


@lru_cache(maxsize=8)
def _texture_tensor(texture: SpeckleTexture, device: str) -> torch.Tensor:
    return torch.from_numpy(texture.values().view(np.int32).reshape(-1).copy()).to(device)


def scatterer_iq(texture: SpeckleTexture, table: torch.Tensor, origin: torch.Tensor,
                 direction: torch.Tensor, r: torch.Tensor, labels: torch.Tensor,
                 backscatter: torch.Tensor, threshold: torch.Tensor,
                 gain: torch.Tensor) -> torch.Tensor:
    """(2, B, L, S) float32 I/Q of the scatterers at ``origin[b] + r[b, l, s] *
    direction[b, l]`` (texture cells, plus :data:`CELL_OFFSET`): the texture's complex
    amplitude, kept where its power exceeds ``threshold`` of the sample's label and
    scaled by the label's ``backscatter`` and by ``gain`` (B, L, S).

    ``table`` is :meth:`SpeckleTexture.table` on the device; ``labels`` (B, L, S) int32
    (the index into the per-label tables)."""
    B, L, S = labels.shape
    m, nt = texture.n_cells - 1, texture.n_cells
    tidx = None
    for ax in range(3):
        c = torch.addcmul(origin[:, ax, None, None], direction[:, :, ax, None], r)
        c = c.to(torch.int32).bitwise_and_(m)
        tidx = c if tidx is None else tidx.mul_(nt).add_(c)
    # One 4-byte gather per sample (re, im as two float16), then planar float32.
    packed = table.index_select(0, tidx.view(-1)).view(torch.float16).view(-1, 2)
    iq = torch.empty((2, B, L, S), dtype=torch.float32, device=gain.device)
    iq.view(2, -1).copy_(packed.t())
    li_flat = labels.reshape(-1)
    power = iq[0].square().addcmul_(iq[1], iq[1])
    amp = backscatter.index_select(0, li_flat).view(B, L, S)
    amp = amp.masked_fill_(power <= threshold.index_select(0, li_flat).view(B, L, S),
                           0.0).mul_(gain)
    return iq.mul_(amp)


def elevation_alignment(R_world_probe: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about world z that turn each probe's elevation axis
    (its y column) onto the texture's +-y axis.

    The yaw is taken modulo pi (the elevation blur is symmetric), so a probe turned
    by 180 degrees reads the same texture.
    """
    R = np.asarray(R_world_probe, dtype=np.float64).reshape(-1, 3, 3)
    ex, ey = R[:, 0, 1], R[:, 1, 1]
    yaw = np.arctan2(ex, ey)
    yaw = np.where(yaw > np.pi / 2, yaw - np.pi, yaw)
    yaw = np.where(yaw <= -np.pi / 2, yaw + np.pi, yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.zeros((len(R), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1] = c, -s
    Rz[:, 1, 0], Rz[:, 1, 1] = s, c
    Rz[:, 2, 2] = 1.0
    return Rz


#: Length of the receiver-noise table; each frame reads a contiguous window of it.
NOISE_LENGTH = 1 << 20


@lru_cache(maxsize=4)
def receiver_noise(device: str = "cpu") -> torch.Tensor:
    """(2, NOISE_LENGTH) float16 white complex Gaussian noise (E|n|^2 = 1), fixed."""
    rng = np.random.default_rng(0x5EED)
    table = rng.standard_normal((2, NOISE_LENGTH), dtype=np.float32) * np.sqrt(0.5)
    return torch.from_numpy(table.astype(np.float16)).to(device)


def noise_offsets(T_world_probe: np.ndarray, seed: int, length: int) -> np.ndarray:
    """(N,) start of each frame's window in the noise table.

    Receiver noise changes from frame to frame, so the window comes from a hash of the
    pose and the seed: a frame gets the same noise alone or in any batch (the output
    stays deterministic), and two poses get unrelated noise.
    """
    if not 0 < length <= NOISE_LENGTH:
        raise ValueError(f"length must be in (0, {NOISE_LENGTH}], got {length}")
    # Rounded to 1e-9 (nanometres, nanoradians): a pose that went through a matrix
    # inverse gets the same noise.
    T = np.asarray(T_world_probe, dtype=np.float64).reshape(-1, 16)
    T = np.ascontiguousarray(np.round(T, 9) + 0.0)  # + 0.0: no negative zero
    salt = int(seed).to_bytes(8, "little", signed=True)
    span = NOISE_LENGTH - length + 1
    return np.array([zlib.crc32(salt + row.tobytes()) % span for row in T], dtype=np.int64)
