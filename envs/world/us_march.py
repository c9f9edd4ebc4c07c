"""Ray marching through a phantom's label volume for the B-mode simulator.

The label volume lives flattened on a torch device (:class:`Volume`, cached per
phantom). :func:`axis_indices` turns ray points (voxel coordinates) into flat voxel
indices, clamping each axis so that points outside take the nearest face voxel.

:func:`march_shown` marches the image-plane lines and resamples them uniform in time
of flight; :func:`side_echoes` finds, for the rays beside the image plane (the
elevation rays of :mod:`envs.world.ultrasound`), only where their first bone shows
and how it echoes; :func:`refine_boundary` locates label boundaries by bisection and
:func:`incidence_cos` the incidence angle by a Sobel stencil. Each runs as one compiled
(numba) loop on the CPU, on a fork-safe thread pool (:mod:`envs.core.numba_threads`),
and as its torch reference elsewhere (other devices, or no numba), which the compiled
loop is tested against; the side rays' reference is :func:`first_bone`, a full march
and a search.

Units: positions in voxel coordinates (plus 0.5, so truncation rounds to the nearest
voxel), directions in voxels per metre, radii in metres.
"""

from __future__ import annotations

import weakref

import numpy as np
import torch

from envs.core import labels as lab
from envs.world.phantom import Phantom

try:  # the compiled loop; the torch reference runs where numba is missing
    import numba
    from numba import njit

    from envs.core.numba_threads import run_rows
except ImportError:  # pragma: no cover - numba is a dependency
    numba = None


# Sobel stencil over the 27 neighbours: derivative along one axis, smoothing [1, 2, 1]
# along the other two. Row k of _OFFSETS goes with row k of _SOBEL.
_OFFSETS = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"),
                    -1).reshape(-1, 3)
_SMOOTH = np.array([1.0, 2.0, 1.0])
_SOBEL = np.stack([_OFFSETS[:, a] * np.prod([_SMOOTH[_OFFSETS[:, b] + 1]
                                             for b in range(3) if b != a], axis=0)
                   for a in range(3)], axis=1)


class Volume:
    """The label volume flattened on a device.

    Samples outside the volume take the label of the nearest face voxel: the tissue
    at the volume's sides and bottom continues outward (a patient is wider and deeper
    than the cropped volume), and above the skin that is air.
    """

    def __init__(self, phantom: Phantom, device: torch.device):
        self.dims = phantom.labels.shape
        self.flat = torch.from_numpy(np.ascontiguousarray(phantom.labels).reshape(-1)).to(device)
        self.index_dtype = torch.int32 if phantom.labels.size < 2**31 else torch.int64
        self.spacing_m = phantom.spacing_m
        self.origin_m = phantom.origin_m.copy()


_VOLUMES: list[tuple[weakref.ref, tuple, Volume]] = []


def prepared_volume(phantom: Phantom, device: torch.device) -> Volume:
    """The :class:`Volume` of ``phantom`` on ``device`` (the last two are cached by
    identity of ``phantom.labels``: edit a phantom by building a new one)."""
    key = (phantom.labels.shape, phantom.spacing_m, tuple(phantom.origin_m), str(device))
    for ref, k, vol in _VOLUMES:
        if ref() is phantom.labels and k == key:
            return vol
    vol = Volume(phantom, device)
    _VOLUMES.insert(0, (weakref.ref(phantom.labels), key, vol))
    del _VOLUMES[2:]
    return vol


def axis_indices(origin: torch.Tensor, direction: torch.Tensor, r: torch.Tensor,
                 dims: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """(B, L, S) linear voxel index of ``origin[b] + r[s] * direction[b, l]``
    (``origin`` (B, 3), ``direction`` (B, L, 3), ``r`` (S,) or (B, L, S)), clamped per
    axis into [0, dim - 1] (points outside take the nearest face voxel)."""
    idx = None
    for ax, n_ax in enumerate(dims):
        c = torch.addcmul(origin[:, ax, None, None], direction[:, :, ax, None], r)
        c = c.clamp_(0.0, n_ax - 1).to(dtype)
        idx = c if idx is None else idx.mul_(n_ax).add_(c)
    return idx


def point_labels(vol: Volume, points: torch.Tensor) -> torch.Tensor:
    """(...) uint8 labels at (..., 3) voxel coordinates (+0.5 for rounding), each axis
    clamped into the volume (points outside take the nearest face voxel)."""
    idx = None
    for ax, n_ax in enumerate(vol.dims):
        c = points[..., ax].clamp(0.0, n_ax - 1).to(vol.index_dtype)
        idx = c if idx is None else idx.mul_(n_ax).add_(c)
    return vol.flat.index_select(0, idx.reshape(-1)).view(idx.shape)


def refine_boundary(vol: Volume, origin: torch.Tensor, direction: torch.Tensor,
                    r_lo: torch.Tensor, r_hi: torch.Tensor, lab_lo: torch.Tensor,
                    steps: int, compiled: bool | None = None) -> torch.Tensor:
    """(K,) radius (metres) of the label boundary between ``r_lo`` (label ``lab_lo``)
    and ``r_hi`` on the rays ``origin + r * direction`` ((K, 3) voxel coordinates + 0.5,
    voxels per metre), by ``steps`` bisections: the middle of the last bracket.
    ``compiled``: the numba loop (CPU only; None: where it can run)."""
    if compiled is None:
        compiled = numba is not None and vol.flat.device.type == "cpu"
    if compiled:
        out = np.empty(len(r_lo), np.float32)
        nx, ny, nz = vol.dims
        run_rows(_refine_kernel, len(out), vol.flat.numpy(), nx, ny, nz, _f32(origin),
                 _f32(direction), _f32(r_lo), _f32(r_hi),
                 np.ascontiguousarray(lab_lo.numpy(), np.uint8), int(steps), out)
        return torch.from_numpy(out)
    lo, hi = r_lo.clone(), r_hi.clone()
    lab_lo = lab_lo.to(torch.uint8)
    for _ in range(int(steps)):
        mid = 0.5 * (lo + hi)
        same = point_labels(vol, torch.addcmul(origin, direction, mid[:, None])) == lab_lo
        lo = torch.where(same, mid, lo)
        hi = torch.where(same, hi, mid)
    return 0.5 * (lo + hi)


def incidence_cos(vol: Volume, impedance: torch.Tensor, centre: torch.Tensor,
                  direction: torch.Tensor, compiled: bool | None = None) -> torch.Tensor:
    """(K,) |cos| of the angle between ``direction`` (K, 3) and the impedance gradient
    at ``centre`` (K, 3) voxel coordinates (+0.5 for rounding), by a 3x3x3 Sobel
    stencil of 0.5 mm steps (at least one voxel); 1 where the gradient vanishes.
    ``impedance``: (256,) float32 per label; ``compiled``: the numba loop (CPU only;
    None: where it can run)."""
    if compiled is None:
        compiled = numba is not None and vol.flat.device.type == "cpu"
    step = max(1, int(round(0.5e-3 / vol.spacing_m)))
    if compiled and len(centre):
        out = np.empty(len(centre), np.float32)
        nx, ny, nz = vol.dims
        run_rows(_sobel_kernel, len(out), vol.flat.numpy(), nx, ny, nz, _f32(impedance),
                 _f32(centre), _f32(direction), step, _OFFSETS.astype(np.int64),
                 _SOBEL.astype(np.float32), out)
        return torch.from_numpy(out)
    offs = torch.tensor(_OFFSETS * step, dtype=torch.float32, device=centre.device)
    labels = point_labels(vol, centre[:, None, :] + offs[None])
    zn = impedance.index_select(0, labels.view(-1).int())
    sobel = torch.tensor(_SOBEL, dtype=torch.float32, device=centre.device)
    grad = zn.view(-1, 27) @ sobel
    gnorm = grad.norm(dim=1)
    cos = (grad * direction).sum(1).abs_() / (gnorm * direction.norm(dim=1)).clamp_min(1e-12)
    return torch.where(gnorm > 1e-6, cos, torch.ones_like(cos))


def first_bone(vol: Volume, is_bone: np.ndarray, origin: torch.Tensor,
               direction: torch.Tensor, r: torch.Tensor
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first bone sample of rays ``origin[b, e] + r[s] * direction[b, l]``, by a full
    march and a search (the reference of :func:`side_echoes`' compiled loop).

    Args:
        vol: the label volume.
        is_bone: (256,) bool per label.
        origin: (B, E, 3) float32 ray origins (voxel coordinates + 0.5).
        direction: (B, L, 3) float32 line directions (voxels per metre).
        r: (S,) float32 sample radii (metres).

    Returns:
        ``(s, before, bone)``, each (B, E, L): the first bone sample (int64, S where
        the ray reaches none), the label of the sample before it (AIR when it is the
        first) and the bone label (uint8; both 0 where there is no bone).
    """
    B, E, _ = origin.shape
    L, S = direction.shape[1], len(r)
    o = origin.reshape(B * E, 3)
    d = direction.repeat_interleave(E, dim=0)
    labels = vol.flat.index_select(0, axis_indices(o, d, r, vol.dims, vol.index_dtype)
                                   .view(-1)).view(B, E, L, S).cpu().numpy()
    bone = np.take(is_bone, labels)
    s = bone.argmax(-1)
    hit = np.take_along_axis(bone, s[..., None], -1)[..., 0]
    s = np.where(hit, s, S)
    sc = np.minimum(s, S - 1)[..., None]
    before = np.where(s > 0, np.take_along_axis(labels, np.maximum(sc - 1, 0), -1)[..., 0],
                      lab.AIR)
    bone_lab = np.take_along_axis(labels, sc, -1)[..., 0]
    return (s.astype(np.int64), np.where(hit, before, 0).astype(np.uint8),
            np.where(hit, bone_lab, 0).astype(np.uint8))


def march_shown(vol: Volume, slowness: torch.Tensor, origin: torch.Tensor,
                direction: torch.Tensor, r: torch.Tensor, n_shown: int,
                compiled: bool | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """March lines at the uniform true radii ``r`` and resample them uniform in time of
    flight.

    Each true sample of label ``v`` advances the display by ``slowness[v]`` samples
    (1540 m/s over the tissue's speed); displayed sample ``k`` takes the label of the
    true sample nearest to where the display reaches ``k``.

    Args:
        vol: the label volume.
        slowness: (256,) float32 displayed samples per true sample of each label.
        origin: (B, 3) float32 line origins (voxel coordinates + 0.5).
        direction: (B, L, 3) float32 line directions (voxels per metre).
        r: (M,) float32 uniform true radii (metres), ``M >= n_shown``.
        n_shown: displayed samples per line.
        compiled: use the numba loop (CPU only); None: where it can run.

    Returns:
        ``(labels, x, shown)``: (B, L, n_shown) uint8 labels, (B, L, n_shown) float32
        fractional true sample of each displayed sample, and (B, L, M) float32 the
        displayed position of each true sample.
    """
    if compiled is None:
        compiled = numba is not None and vol.flat.device.type == "cpu"
    if compiled:
        B, L = direction.shape[:2]
        M = len(r)
        labels = np.empty((B, L, n_shown), np.uint8)
        x = np.empty((B, L, n_shown), np.float32)
        shown = np.empty((B, L, M), np.float32)
        nx, ny, nz = vol.dims
        run_rows(_march_kernel, B * L, vol.flat.numpy(), nx, ny, nz, _f32(origin),
                 _f32(direction), _f32(r), _f32(slowness), labels, x, shown)
        return torch.from_numpy(labels), torch.from_numpy(x), torch.from_numpy(shown)
    return _march_reference(vol, slowness, origin, direction, r, n_shown)


def _march_reference(vol: Volume, slowness: torch.Tensor, origin: torch.Tensor,
                     direction: torch.Tensor, r: torch.Tensor, n_shown: int):
    B, L = direction.shape[:2]
    M = len(r)
    true = vol.flat.index_select(0, axis_indices(origin, direction, r, vol.dims,
                                                 vol.index_dtype).view(-1)).view(B * L, M)
    step = slowness.index_select(0, true.view(-1).to(torch.int32)).view(B * L, M)
    shown = step.cumsum(-1).sub_(step)
    k = torch.arange(n_shown, dtype=torch.float32, device=true.device)
    k = k.expand(B * L, n_shown).contiguous()
    j = torch.searchsorted(shown, k, right=True).clamp_(1, M - 1)
    x = (j - 1).to(torch.float32).add_((k - shown.gather(1, j - 1))
                                       .div_(step.gather(1, j - 1))).clamp_(max=M - 1)
    labels = true.gather(1, (x + 0.5).to(torch.int64))
    return (labels.view(B, L, n_shown), x.view(B, L, n_shown), shown.view(B, L, M))


def _f32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.numpy(), np.float32)


def side_echoes(vol: Volume, is_bone: np.ndarray, impedance: torch.Tensor, origin: torch.Tensor,
                direction: torch.Tensor, r: torch.Tensor, shown: torch.Tensor, steps: int,
                compiled: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The first bone of rays beside the image plane, where it shows and how it echoes.

    Each ray ``origin[b, e] + r * direction[b, l]`` is marched to its first bone
    (:func:`first_bone`), the boundary located by ``steps`` bisections
    (:func:`refine_boundary`), mapped to a displayed sample by the line's time of
    flight ``shown`` (B, L, M), and its echo taken as the normal-incidence reflection
    from the tissue before it (gel for air: a coupled face) times cos^2 of the
    incidence (:func:`incidence_cos`).

    Returns:
        ``(t, amp)``, each (B, E, L) float32: the displayed position (fractional
        sample; inf where the ray meets no bone) and the echo amplitude (reflection x
        cos^2, before any gain; 0 where none).
    """
    if compiled is None:
        compiled = numba is not None and vol.flat.device.type == "cpu"
    B, E, _ = origin.shape
    L = direction.shape[1]
    if compiled:
        t = np.empty((B, E, L), np.float32)
        amp = np.zeros((B, E, L), np.float32)
        nx, ny, nz = vol.dims
        step = max(1, int(round(0.5e-3 / vol.spacing_m)))
        run_rows(_side_echo_kernel, B * E * L, vol.flat.numpy(), nx, ny, nz, _f32(origin),
                 _f32(direction), _f32(r), np.ascontiguousarray(is_bone, np.bool_),
                 _f32(impedance), _f32(shown), int(steps), step, _OFFSETS.astype(np.int64),
                 _SOBEL.astype(np.float32), lab.AIR, lab.GEL, t, amp)
        return torch.from_numpy(t), torch.from_numpy(amp)
    dev = origin.device
    s, before, bone = (torch.from_numpy(a).to(dev) for a in
                       first_bone(vol, is_bone, origin, direction, r))
    t = torch.full((B, E, L), float("inf"), dtype=torch.float32, device=dev)
    amp = torch.zeros((B, E, L), dtype=torch.float32, device=dev)
    b, e, ln = torch.nonzero((s >= 1) & (s < len(r))).unbind(1)
    s, before, bone = s[b, e, ln], before[b, e, ln], bone[b, e, ln]
    r_lo, r_hi = r[s - 1], r[s]
    o, d = origin[b, e], direction[b, ln]
    r_b = refine_boundary(vol, o, d, r_lo, r_hi, before, steps, compiled=False)
    sh = shown[b, ln]
    lo, hi = sh.gather(1, (s - 1)[:, None])[:, 0], sh.gather(1, s[:, None])[:, 0]
    t[b, e, ln] = lo + (hi - lo) * (r_b - r_lo) / (r_hi - r_lo)
    before, bone = before.to(torch.int32), bone.to(torch.int32)
    z_before = torch.where(before == lab.AIR, impedance[lab.GEL], impedance[before])
    z_bone = impedance[bone]
    refl = (z_bone - z_before).abs_() / (z_bone + z_before)
    centre = torch.addcmul(o, d, r_b[:, None])
    amp[b, e, ln] = refl * incidence_cos(vol, impedance, centre, d, compiled=False).square_()
    return t, amp


if numba is not None:
    @njit(nogil=True, cache=True, inline="always")
    def _voxel(flat, nx, ny, nz, x, y, z):  # pragma: no cover - compiled
        """Label at voxel coordinates (x, y, z) (+0.5), each clamped into the volume."""
        zero = np.float32(0.0)
        x = min(max(x, zero), np.float32(nx - 1))
        y = min(max(y, zero), np.float32(ny - 1))
        z = min(max(z, zero), np.float32(nz - 1))
        return flat[(np.int64(x) * ny + np.int64(y)) * nz + np.int64(z)]

    @njit(nogil=True, cache=True, inline="always")
    def _bisect(flat, nx, ny, nz, ox, oy, oz, dx, dy, dz, lo, hi, lab_lo,
                steps):  # pragma: no cover - compiled
        """Middle of the last bracket of ``steps`` bisections of the boundary between
        radii ``lo`` (label ``lab_lo``) and ``hi`` on the ray o + r d."""
        half = np.float32(0.5)
        for _ in range(steps):
            mid = half * (lo + hi)
            if _voxel(flat, nx, ny, nz, ox + dx * mid, oy + dy * mid, oz + dz * mid) == lab_lo:
                lo = mid
            else:
                hi = mid
        return half * (lo + hi)

    @njit(nogil=True, cache=True)
    def _sobel_at(flat, nx, ny, nz, impedance, cx, cy, cz, d0, d1, d2, step, offsets,
                  sobel):  # pragma: no cover - compiled
        g0 = np.float32(0.0)
        g1 = np.float32(0.0)
        g2 = np.float32(0.0)
        for n in range(27):
            zn = impedance[_voxel(flat, nx, ny, nz, cx + np.float32(offsets[n, 0] * step),
                                  cy + np.float32(offsets[n, 1] * step),
                                  cz + np.float32(offsets[n, 2] * step))]
            g0 += zn * sobel[n, 0]
            g1 += zn * sobel[n, 1]
            g2 += zn * sobel[n, 2]
        gn = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        dn = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if gn > 1e-6:
            return abs(g0 * d0 + g1 * d1 + g2 * d2) / max(gn * dn, np.float32(1e-12))
        return np.float32(1.0)

    @njit(nogil=True, cache=True)
    def _side_echo_kernel(flat, nx, ny, nz, origin, direction, r, is_bone, impedance, shown,
                          steps, step, offsets, sobel, air, gel, out_t, out_amp, start,
                          stop):  # pragma: no cover - compiled
        E = origin.shape[1]
        L, M = direction.shape[1], r.shape[0]
        for t in range(start, stop):
            b = t // (E * L)
            e = (t // L) % E
            ln = t % L
            ox, oy, oz = origin[b, e, 0], origin[b, e, 1], origin[b, e, 2]
            dx, dy, dz = direction[b, ln, 0], direction[b, ln, 1], direction[b, ln, 2]
            prev = air
            hit = -1
            bone = 0
            for s in range(M):
                v = _voxel(flat, nx, ny, nz, ox + dx * r[s], oy + dy * r[s], oz + dz * r[s])
                if is_bone[v]:
                    hit = s
                    bone = v
                    break
                prev = v
            if hit < 1:
                out_t[b, e, ln] = np.inf
                out_amp[b, e, ln] = np.float32(0.0)
                continue
            rb = _bisect(flat, nx, ny, nz, ox, oy, oz, dx, dy, dz, r[hit - 1], r[hit], prev,
                         steps)
            s0, s1 = shown[b, ln, hit - 1], shown[b, ln, hit]
            out_t[b, e, ln] = s0 + (s1 - s0) * (rb - r[hit - 1]) / (r[hit] - r[hit - 1])
            z0 = impedance[gel] if prev == air else impedance[prev]  # a coupled face
            zb = impedance[bone]
            c = _sobel_at(flat, nx, ny, nz, impedance, ox + dx * rb, oy + dy * rb,
                          oz + dz * rb, dx, dy, dz, step, offsets, sobel)
            out_amp[b, e, ln] = abs(zb - z0) / (zb + z0) * c * c

    @njit(nogil=True, cache=True)
    def _refine_kernel(flat, nx, ny, nz, origin, direction, r_lo, r_hi, lab_lo, steps,
                       out, start, stop):  # pragma: no cover - compiled
        for i in range(start, stop):
            out[i] = _bisect(flat, nx, ny, nz, origin[i, 0], origin[i, 1], origin[i, 2],
                             direction[i, 0], direction[i, 1], direction[i, 2], r_lo[i],
                             r_hi[i], lab_lo[i], steps)

    @njit(nogil=True, cache=True)
    def _sobel_kernel(flat, nx, ny, nz, impedance, centre, direction, step, offsets,
                      sobel, out, start, stop):  # pragma: no cover - compiled
        for i in range(start, stop):
            out[i] = _sobel_at(flat, nx, ny, nz, impedance, centre[i, 0], centre[i, 1],
                               centre[i, 2], direction[i, 0], direction[i, 1],
                               direction[i, 2], step, offsets, sobel)

    @njit(nogil=True, cache=True)
    def _march_kernel(flat, nx, ny, nz, origin, direction, r, slowness,
                      labels, x_out, shown, start, stop):  # pragma: no cover - compiled
        L = direction.shape[1]
        M, S = r.shape[0], labels.shape[2]
        for t in range(start, stop):
            b = t // L
            ln = t % L
            true = np.empty(M, np.uint8)
            pos = np.float32(0.0)
            k = 0
            for s in range(M):
                v = _voxel(flat, nx, ny, nz, origin[b, 0] + direction[b, ln, 0] * r[s],
                           origin[b, 1] + direction[b, ln, 1] * r[s],
                           origin[b, 2] + direction[b, ln, 2] * r[s])
                true[s] = v
                shown[b, ln, s] = pos
                step = slowness[v]
                nxt = pos + step
                # displayed samples k in [pos, nxt) come from this true sample
                while k < S and (k < nxt or s == M - 1):
                    xf = np.float32(s) + (np.float32(k) - pos) / step
                    if xf > M - 1:
                        xf = np.float32(M - 1)
                    x_out[b, ln, k] = xf
                    k += 1
                pos = nxt
            for k in range(S):
                labels[b, ln, k] = true[min(np.int64(x_out[b, ln, k] + 0.5), M - 1)]
