"""ShapeCompleter: a small VRCNet-style probabilistic point-cloud completion network.

Structure (Pan et al. 2021, scaled down to train on a 2-core CPU):

* a PointNet encoder of the partial (normalised units) -> feature ``f_p``; with the
  one-hot level it parameterises the posterior ``q(z | partial)``;
* in training only, a second encoder of the complete cloud gives the prior
  ``p(z | complete)``; the loss holds ``KL(q || p)`` (p held fixed) and ``KL(p || N(0, I))``;
* a coarse decoder that deforms the level's mean shape, first placed on the partial by
  rigid ICP (the strong template baseline of :mod:`completion.baselines`), point by point
  from ``(template point, z, f)``; its last layer starts at zero, so training starts
  from the fitted template and learns what the template gets wrong (used on both paths);
* a refinement stage that merges the coarse points with observed points (a 0/1 flag
  channel tells them apart), mixes per-point and pooled features and splits each point
  into ``UP`` offset copies -> ``N_OUT`` points, so observed detail is kept.

All network clouds are in the paper's normalised units (centre on the partial's
centroid, scale by ``1 / (left-right extent in mm + 30 mm)``);
:meth:`ShapeCompleter.complete` and :meth:`ShapeCompleter.sample` take and return world
metres and normalise inside.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from completion.baselines import MeanShapeTemplate
from completion.metrics import Normalization
from completion.partial import resample
from envs.core.geometry import farthest_points
from envs.core.inference import CompiledNet
from envs.core.io import WEIGHTS_DIR, load_network
from envs.core.labels import LUMBAR

LEVELS = LUMBAR  #: the levels the network completes (envs.core.labels.LUMBAR)
WEIGHTS_FILE = WEIGHTS_DIR / "completion.pt"
REBUILD_COMMAND = "python -m completion.train"


@dataclass(frozen=True)
class CompleterConfig:
    """Sizes of the network (point counts and widths)."""

    n_in: int = 2048  #: partial points fed to the encoder
    n_coarse: int = 1536  #: coarse decoder points (template points deformed)
    n_template: int = 4096  #: points kept per level's mean shape (ICP target, metres)
    icp_points: int = 1024  #: partial points the template is fitted to
    icp_iterations: int = 30
    #: offsets (mm, world y: cranial) of the template fit's ICP starts, the best fit kept
    #: (:meth:`completion.baselines.MeanShapeTemplate.fit_to`); chosen on training patients
    icp_starts_mm: tuple[float, ...] = (0.0, -8.0, 8.0)
    n_merge_input: int = 512  #: observed points merged with the coarse ones
    up: int = 2  #: offsets per merged point: n_out = up * (n_coarse + n_merge_input)
    feat: int = 256  #: global feature width
    enc_hidden: int = 128  #: hidden width of the encoders' second stage (most of the cost)
    z_dim: int = 128  #: latent size
    n_levels: int = len(LEVELS)
    max_offset: float = 0.08  #: largest refinement offset (units, ~8 mm)

    def __post_init__(self) -> None:
        starts = tuple(float(v) for v in self.icp_starts_mm)  # a checkpoint may hold a list
        if not starts or not all(np.isfinite(v) for v in starts):
            raise ValueError(f"icp_starts_mm must be one or more finite offsets (mm), got "
                             f"{self.icp_starts_mm}")
        object.__setattr__(self, "icp_starts_mm", starts)

    @property
    def n_out(self) -> int:
        return self.up * (self.n_coarse + self.n_merge_input)


def _mlp1d_const(mlp: nn.Sequential, x: torch.Tensor, const: torch.Tensor) -> torch.Tensor:
    """``mlp(cat([x, const.expand(n)], dim=1))`` without expanding ``const``.

    ``x`` (B, C, n) per-point features, ``const`` (B, K, 1) the same for every point of
    a cloud: the first layer's K columns act on it once per cloud, as a bias, which
    saves their cost at every point (same weights, same result)."""
    first = mlp[0]
    c = x.shape[1]
    w = first.weight[:, :, 0]
    bias = const[:, :, 0] @ w[:, c:].t() + first.bias  # (B, out)
    y = torch.nn.functional.conv1d(x, first.weight[:, :c]) + bias[:, :, None]
    return mlp[1:](y)


def _mlp1d(sizes: list[int], last_act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Conv1d(a, b, 1))
        if i < len(sizes) - 2 or last_act:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class PointEncoder(nn.Module):
    """PointNet: (B, N, 3) -> (B, feat) by shared MLPs, a max-pool and a second stage."""

    def __init__(self, feat: int, hidden: int = 128):
        super().__init__()
        self.first = _mlp1d([3, 64, 128])
        self.second = _mlp1d([256, hidden, feat], last_act=False)

    def forward(self, pts: torch.Tensor) -> torch.Tensor:
        x = self.first(pts.transpose(1, 2))
        g = x.amax(dim=2, keepdim=True)  # the max's values, without its indices
        return _mlp1d_const(self.second, x, g).amax(dim=2)


class Gaussian(nn.Module):
    """Feature -> (mu, logvar) of a diagonal Gaussian over z."""

    def __init__(self, d_in: int, z_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, 256), nn.ReLU(inplace=True),
                                 nn.Linear(256, 2 * z_dim))

    def forward(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, logvar = self.net(f).chunk(2, dim=1)
        return mu, logvar.clamp(-10.0, 5.0)


class ShapeCompleter(nn.Module):
    """Probabilistic completion of one vertebra from a partial cloud (see module doc)."""

    def __init__(self, config: CompleterConfig | None = None):
        super().__init__()
        c = self.config = config or CompleterConfig()
        cond = c.feat + c.n_levels
        self.enc_partial = PointEncoder(c.feat, c.enc_hidden)
        self.enc_complete = PointEncoder(c.feat, c.enc_hidden)
        self.posterior = Gaussian(cond, c.z_dim)
        self.prior = Gaussian(cond, c.z_dim)
        # Per-level mean shapes (world metres, centred, world orientation; the first
        # n_coarse points are a farthest-point subset), set from data by set_templates.
        # Until then an ellipsoid shell of vertebra size keeps an untrained network defined.
        self.register_buffer("templates", _ellipsoid(c.n_template)[None].repeat(
            c.n_levels, 1, 1))
        # Deformation MLP per template point: (xyz, z, f) -> offset. Its first layer is
        # split: the (z, f) part is the same for every point of a cloud, so it is applied
        # once per cloud as a bias.
        self.dec_cond = nn.Linear(c.z_dim + cond, 128)
        self.dec_xyz = nn.Conv1d(3, 128, 1)
        self.decoder = _mlp1d([128, 128, 3], last_act=False)
        nn.init.zeros_(self.decoder[-1].weight)
        nn.init.zeros_(self.decoder[-1].bias)
        self._fitter = None
        #: Inference backend of complete_many and complete_with_uncertainty, the calls of
        #: the scan pipeline (envs.core.inference.CompiledNet: "auto", "openvino" or
        #: "torch"; None: its default); sample and complete_and_sample run torch.
        self.backend: str | None = None
        self._graph: CompiledNet | None = None
        self._graph_key: tuple | None = None
        self.ref_local = _mlp1d([4, 64, 128])
        self.ref_cond = nn.Linear(cond + c.z_dim, 64)
        self.ref_mix = _mlp1d([128 + 128 + 64, 128, 64])
        self.up_code = nn.Parameter(torch.randn(c.up, 8) * 0.5)
        self.ref_out = _mlp1d([64 + 8, 64, 3], last_act=False)

    # ------------------------------------------------------------------ network parts
    def _cond(self, feat: torch.Tensor, level_idx: torch.Tensor) -> torch.Tensor:
        onehot = nn.functional.one_hot(level_idx.long(), self.config.n_levels).to(feat.dtype)
        return torch.cat([feat, onehot], dim=1)

    def decode_coarse(self, z: torch.Tensor, cond: torch.Tensor,
                      template: torch.Tensor) -> torch.Tensor:
        """(B, n_coarse, 3): the fitted template (B, n_coarse, 3) deformed point by point."""
        h = self.dec_cond(torch.cat([z, cond], dim=1))[:, :, None]
        x = torch.relu(self.dec_xyz(template.transpose(1, 2)) + h)
        return template + self.decoder(x).transpose(1, 2)

    def decode(self, z: torch.Tensor, cond: torch.Tensor, partial: torch.Tensor,
               template: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(coarse (B, n_coarse, 3), fine (B, n_out, 3)) from z, condition, the partial and
        the fitted template."""
        c = self.config
        coarse = self.decode_coarse(z, cond, template)
        obs = _merge_subset(partial, c.n_merge_input)
        merged = torch.cat([coarse, obs], dim=1)
        flag = torch.cat([torch.zeros_like(coarse[..., :1]), torch.ones_like(obs[..., :1])], 1)
        x = self.ref_local(torch.cat([merged, flag], dim=2).transpose(1, 2))
        n = x.shape[2]
        g = x.amax(dim=2, keepdim=True)
        h = self.ref_cond(torch.cat([cond, z], dim=1))[:, :, None]
        x = _mlp1d_const(self.ref_mix, x, torch.cat([g, h], dim=1))  # (B, 64, n)
        b = x.shape[0]
        code = self.up_code.t()[None, :, :, None].expand(b, -1, -1, n)  # (B, 8, up, n)
        x = x[:, :, None, :].expand(-1, -1, c.up, -1)
        off = self.ref_out(torch.cat([x, code], dim=1).reshape(b, 72, c.up * n))
        off = c.max_offset * torch.tanh(off).transpose(1, 2)  # (B, up*n, 3)
        fine = merged.repeat(1, c.up, 1) + off
        return coarse, fine

    def forward(self, partial: torch.Tensor, level_idx: torch.Tensor, template: torch.Tensor,
                complete: torch.Tensor | None = None, sample: bool = False) -> dict:
        """Run the network on normalised clouds.

        Args:
            partial: (B, n_in, 3) normalised units (an even farthest-point subset).
            level_idx: (B,) 0..4 for L1..L5.
            template: (B, n_coarse, 3) the level's mean shape fitted to the partial, in
                the partial's units (:meth:`fit_template`).
            complete: (B, M, 3) truth in the same units; adds the prior path and KL terms.
            sample: draw z from q instead of taking its mean (inference).

        Returns a dict with ``coarse``, ``fine`` and, with ``complete``, ``coarse_prior``,
        ``kl_qp`` and ``kl_p`` (per-sample KL, (B,)).
        """
        cond = self._cond(self.enc_partial(partial), level_idx)
        mu_q, lv_q = self.posterior(cond)
        out: dict[str, torch.Tensor] = {}
        if complete is not None:
            cond_c = self._cond(self.enc_complete(complete), level_idx)
            mu_p, lv_p = self.prior(cond_c)
            z_p = mu_p + torch.randn_like(mu_p) * (0.5 * lv_p).exp()
            out["coarse_prior"] = self.decode_coarse(z_p, cond_c, template)
            out["kl_qp"] = _kl(mu_q, lv_q, mu_p.detach(), lv_p.detach())
            out["kl_p"] = _kl(mu_p, lv_p, torch.zeros_like(mu_p), torch.zeros_like(lv_p))
        use_sample = sample or (self.training and complete is not None)
        z = mu_q + torch.randn_like(mu_q) * (0.5 * lv_q).exp() if use_sample else mu_q
        out["coarse"], out["fine"] = self.decode(z, cond, partial, template)
        return out

    # ------------------------------------------------------------------ templates
    @torch.no_grad()
    def set_templates(self, templates: dict[str, np.ndarray]) -> None:
        """Set the per-level mean shapes ((n, 3) world metres, any centre, n >= n_template),
        e.g. ``MeanShapeTemplate.fit(...).templates`` of training vertebrae."""
        c = self.config
        for level, pts in templates.items():
            if level not in LEVELS:
                raise ValueError(f"template level must be one of {LEVELS}, got {level!r}")
            pts = np.asarray(pts, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < c.n_template:
                raise ValueError(f"template of {level} must be (n >= {c.n_template}, 3), "
                                 f"got {pts.shape}")
            pts = pts - pts.mean(0)
            pts = pts[farthest_points(pts, c.n_template)]
            first = farthest_points(pts, c.n_coarse)
            order = np.concatenate([first, np.setdiff1d(np.arange(len(pts)), first)])
            self.templates[LEVELS.index(level)] = torch.as_tensor(pts[order],
                                                                  dtype=self.templates.dtype)
        self._fitter = None

    def _load_from_state_dict(self, *args, **kwargs):
        self._fitter = None  # the ICP targets follow the loaded templates
        super()._load_from_state_dict(*args, **kwargs)

    def fit_template(self, partial_m: np.ndarray, level: str) -> np.ndarray:
        """(n_coarse, 3) world metres: ``level``'s mean shape fitted to the partial by
        trimmed rigid ICP (:meth:`MeanShapeTemplate.fit_to`, fast path: a strided
        subset of ``icp_points`` partial points, neighbours by a voxel table), the best of
        the starts ``icp_starts_mm``."""
        c = self.config
        if self._fitter is None:
            self._fitter = MeanShapeTemplate({lv: self.templates[i].double().cpu().numpy()
                                              for i, lv in enumerate(LEVELS)})
        fitted = self._fitter.fit_to(partial_m, level, iterations=c.icp_iterations,
                                     max_points=c.icp_points, grid=True,
                                     starts_m=tuple(1e-3 * v for v in c.icp_starts_mm))
        return fitted[: c.n_coarse]

    def fit_templates_units(self, partial: np.ndarray, level_idx: np.ndarray,
                            center_m: np.ndarray, scale_per_m: np.ndarray) -> np.ndarray:
        """(P, n_coarse, 3) fitted templates, in units, of normalised partials (P, N, 3)
        with their normalisations (``center_m`` (P, 3), ``scale_per_m`` (P,))."""
        out = np.empty((len(partial), self.config.n_coarse, 3), dtype=np.float32)
        for i in range(len(partial)):
            world = partial[i] / scale_per_m[i] + center_m[i]
            fitted = self.fit_template(world, LEVELS[int(level_idx[i])])
            out[i] = (fitted - center_m[i]) * scale_per_m[i]
        return out

    # ------------------------------------------------------------------ world-metre API
    def _prepare(self, points_m: np.ndarray, level: str):
        if level not in LEVELS:
            raise ValueError(f"level must be one of {LEVELS}, got {level!r}")
        pts = np.asarray(points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be an (N, 3) array of world metres, got {pts.shape}")
        if len(pts) == 0:
            raise ValueError(f"the partial cloud of {level} is empty: nothing to complete")
        if not np.all(np.isfinite(pts)):
            raise ValueError(f"the partial cloud of {level} contains NaN or infinite values")
        norm = Normalization.from_partial(pts)
        inp = resample(pts, self.config.n_in, warn=True)
        tpl = norm.apply(self.fit_template(inp, level)).astype(np.float32)
        return norm, norm.apply(inp).astype(np.float32), LEVELS.index(level), tpl

    def _batch(self, clouds: list[np.ndarray], levels: list[str]):
        if len(clouds) != len(levels) or not len(clouds):
            raise ValueError(f"need as many levels as clouds (>= 1), got {len(clouds)} clouds "
                             f"and {len(levels)} levels")
        prepared = [self._prepare(p, lv) for p, lv in zip(clouds, levels, strict=True)]
        dev = next(self.parameters()).device
        x = torch.from_numpy(np.stack([p[1] for p in prepared])).to(dev)
        idx = torch.tensor([p[2] for p in prepared], device=dev)
        tpl = torch.from_numpy(np.stack([p[3] for p in prepared])).to(dev)
        return [p[0] for p in prepared], x, idx, tpl

    @contextmanager
    def _inference(self):
        """Evaluation mode without gradients, the previous mode restored afterwards."""
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                yield
        finally:
            self.train(was_training)

    def _run_graph(self, x: torch.Tensor, idx: torch.Tensor, tpl: torch.Tensor,
                   eps: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(fine (B, n_out, 3), coarse draws (k B, n_coarse, 3)) of :class:`_Inference`,
        float32 units, by the backend of :attr:`backend`."""
        dev = next(self.parameters()).device
        key = (self.backend, dev)
        if self._graph is None or self._graph_key != key:
            c = self.config
            example = (torch.zeros(2, c.n_in, 3), torch.zeros(2, c.n_levels),  # sizes of
                       torch.zeros(2, c.n_coarse, 3), torch.zeros(4, c.z_dim))  # 1 specialise
            # Always float32: in bfloat16 completed points move by up to 3.9 mm
            # (python -m benchmarks.bench_inference with ROBOUS_PRECISION=bf16).
            self._graph = CompiledNet(_Inference(self), example,
                                      dynamic=[(0,), (0,), (0,), (0,)], backend=self.backend,
                                      precision="f32")
            self._graph_key = key
        onehot = nn.functional.one_hot(idx.long(), self.config.n_levels).float()
        fine, coarse = self._graph(x, onehot, tpl, eps.to(dev))
        return fine, coarse

    def complete_many(self, clouds: list[np.ndarray], levels: list[str]) -> list[np.ndarray]:
        """Complete several vertebrae in one batch: lists of (N_i, 3) world metres."""
        with self._inference():
            norms, x, idx, tpl = self._batch(list(clouds), list(levels))
            fine, _ = self._run_graph(x, idx, tpl, torch.zeros(len(x), self.config.z_dim))
        return [n.invert(f) for n, f in zip(norms, fine.astype(np.float64), strict=True)]

    def complete(self, points: np.ndarray, level: str) -> np.ndarray:
        """(n_out, 3) completed surface, world metres, from a partial (N, 3) world metres.

        Uses the posterior mean. A partial with fewer than ``config.n_in`` points is
        resampled with a warning; an empty one raises ValueError.
        """
        return self.complete_many([points], [level])[0]

    def complete_and_sample(self, clouds: list[np.ndarray], levels: list[str], k: int
                            ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Posterior-mean completions and ``k`` sampled ones of several vertebrae, with
        one encoder pass and one batched decoder pass.

        Returns:
            (means, draws): per cloud, the (n_out, 3) mean completion and the
            (k, n_out, 3) draws from q(z | partial), world metres (as :meth:`complete`
            and :meth:`sample`).
        """
        _check_draws(k)
        with self._inference():
            norms, x, idx, tpl = self._batch(list(clouds), list(levels))
            cond = self._cond(self.enc_partial(x), idx)
            mu, logvar = self.posterior(cond)
            std = (0.5 * logvar).exp()
            z = torch.cat([mu] + [mu + torch.randn_like(mu) * std for _ in range(k)])
            _, fine = self.decode(z, cond.repeat(k + 1, 1), x.repeat(k + 1, 1, 1),
                                  tpl.repeat(k + 1, 1, 1))
        fine = fine.cpu().numpy().astype(np.float64).reshape(k + 1, len(x), -1, 3)
        means = [n.invert(fine[0, i]) for i, n in enumerate(norms)]
        draws = [n.invert(fine[1:, i]) for i, n in enumerate(norms)]
        return means, draws

    def complete_with_uncertainty(self, clouds: list[np.ndarray], levels: list[str], k: int,
                                  generators: list[torch.Generator] | None = None
                                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Posterior-mean completions of several vertebrae and a per-point uncertainty
        from ``k`` posterior draws of the inferred shape, at about half the cost of
        :meth:`complete_and_sample`.

        The draws z ~ q(z | partial) go through the coarse decoder only (the deformed
        template, the part of the output that is inferred); output point i of the
        mean completion comes from merged point ``i mod (n_coarse + n_merge_input)``,
        so it takes that coarse point's spread, and the points refined from observed
        ones take none.

        ``generators`` (one per cloud, default torch's global generator) seed the draws:
        clouds that share a generator draw from it in turn, so a batch of several
        callers' clouds, each with its caller's generator, gets what each caller would
        get alone.

        Returns:
            (means, spreads): per cloud, the (n_out, 3) mean completion (as
            :meth:`complete`) and (n_out,) spreads, metres (the norm of the per-axis
            standard deviation over the draws).
        """
        _check_draws(k)
        if generators is not None and len(generators) != len(clouds):
            raise ValueError(f"need one generator per cloud, got {len(generators)} for "
                             f"{len(clouds)} clouds")
        c = self.config
        with self._inference():
            norms, x, idx, tpl = self._batch(list(clouds), list(levels))
            like = torch.empty(len(x), c.z_dim)
            eps = torch.cat([_standard_normal(like, generators) for _ in range(k)])
            fine, coarse = self._run_graph(x, idx, tpl, eps)
        coarse = coarse.astype(np.float64).reshape(k, len(x), c.n_coarse, 3)
        fine = fine.astype(np.float64)
        n_merged = fine.shape[1] // c.up
        means, spreads = [], []
        for i, norm in enumerate(norms):
            per_coarse = np.linalg.norm(coarse[:, i].std(axis=0), axis=1) / norm.scale_per_m
            merged = np.zeros(n_merged)
            merged[: c.n_coarse] = per_coarse
            means.append(norm.invert(fine[i]))
            spreads.append(np.tile(merged, c.up))
        return means, spreads

    def sample(self, points: np.ndarray, k: int, level: str = "L3") -> np.ndarray:
        """(k, n_out, 3) completions in world metres drawn from q(z | partial).

        Point i of every draw comes from the same decoder slot, so
        ``samples.std(axis=0)`` is a per-point spread (metres) usable as uncertainty.
        """
        _check_draws(k)
        with self._inference():
            (norm,), x, idx, tpl = self._batch([points], [level])
            out = self(x.expand(k, -1, -1), idx.expand(k), tpl.expand(k, -1, -1),
                       sample=True)["fine"]
        return norm.invert(out.cpu().numpy().astype(np.float64))

    # ------------------------------------------------------------------ weights
    def checkpoint(self, half: bool = False, **extra) -> dict:
        """A ``torch.load(weights_only=True)``-safe dict of weights, config and ``extra``.

        ``half`` stores the weights as float16 (half the file; they are loaded back as
        float32, a relative change of about 1e-3 per weight).
        """
        sd = self.state_dict()
        if half:
            sd = {k: v.half() if v.is_floating_point() else v for k, v in sd.items()}
        return {"state_dict": sd, "config": asdict(self.config), **extra}

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> ShapeCompleter:
        if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "config" not in ckpt:
            raise ValueError("checkpoint must be a dict with 'state_dict' and 'config'")
        model = cls(CompleterConfig(**ckpt["config"]))
        model.load_state_dict({k: v.float() if v.is_floating_point() else v
                               for k, v in ckpt["state_dict"].items()})
        return model.eval()

    @classmethod
    def pretrained(cls, path: Path | str | None = None) -> ShapeCompleter:
        """The shipped network (weights/completion.pt), in eval mode on the CPU."""
        model, _ = load_network(path or WEIGHTS_FILE, cls.from_checkpoint, REBUILD_COMMAND)
        return model

    @property
    def n_in(self) -> int:
        """Points per partial cloud the network takes (:class:`completion.completer.Completer`)."""
        return int(self.config.n_in)

    def n_parameters(self, inference_only: bool = True) -> int:
        """Parameter count; ``inference_only`` leaves out the training-only prior path."""
        skip = ("enc_complete.", "prior.") if inference_only else ()
        return sum(p.numel() for n, p in self.named_parameters() if not n.startswith(skip))


class _Inference(nn.Module):
    """The world-metre API's forward pass as one graph (what the backend compiles):
    ``(partial (B, n_in, 3), one-hot level (B, L), fitted template (B, n_coarse, 3),
    eps (k B, z))`` -> ``(fine (B, n_out, 3), coarse draws (k B, n_coarse, 3))``.

    ``fine`` decodes the posterior mean (as :meth:`ShapeCompleter.forward` without
    sampling); draw ``j`` of cloud ``i`` (row ``j B + i``) decodes
    ``mu + eps * sigma`` through the coarse decoder."""

    def __init__(self, model: ShapeCompleter) -> None:
        super().__init__()
        self.model = model

    def forward(self, x, onehot, tpl, eps):
        m = self.model
        cond = torch.cat([m.enc_partial(x), onehot], dim=1)
        mu, logvar = m.posterior(cond)
        _, fine = m.decode(mu, cond, x, tpl)
        k = eps.shape[0] // x.shape[0]
        z = mu.repeat(k, 1) + eps * (0.5 * logvar).exp().repeat(k, 1)
        return fine, m.decode_coarse(z, cond.repeat(k, 1), tpl.repeat(k, 1, 1))


def _ellipsoid(n: int, semi_axes_m=(0.04, 0.03, 0.025)) -> torch.Tensor:
    """(n, 3) evenly spread points of an ellipsoid surface (Fibonacci sphere, metres)."""
    i = np.arange(n) + 0.5
    phi, theta = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    unit = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    return torch.as_tensor(unit * np.asarray(semi_axes_m), dtype=torch.float32)


def _merge_subset(partial: torch.Tensor, n: int) -> torch.Tensor:
    """(B, n, 3): an evenly strided subset of the partial (B, N, 3) for the merge.

    The partial's points are an FPS subset in the source order, so its first points can
    crowd one region; a stride spreads the merged points over the whole partial."""
    step = max(1, partial.shape[1] // n)
    return partial[:, ::step][:, :n]


def _standard_normal(like: torch.Tensor, generators: list | None) -> torch.Tensor:
    """N(0, 1) of ``like``'s shape (B, z): from torch's global generator, or row i from
    ``generators[i]``."""
    if generators is None:
        return torch.randn_like(like)
    return torch.cat([torch.randn((1, like.shape[1]), generator=g, dtype=like.dtype)
                      for g in generators]).to(like.device)


def _check_draws(k) -> None:
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")


def _kl(mu1, lv1, mu2, lv2) -> torch.Tensor:
    """KL(N(mu1, e^lv1) || N(mu2, e^lv2)) summed over z, (B,)."""
    return 0.5 * (lv2 - lv1 + (lv1.exp() + (mu1 - mu2) ** 2) / lv2.exp() - 1.0).sum(dim=1)


def chamfer_loss(pred: torch.Tensor, truth: torch.Tensor, squared: bool = False,
                 chunk: int = 1024) -> torch.Tensor:
    """Per-sample Chamfer distance (B,) between (B, N, 3) and (B, M, 3).

    ``squared=False`` is VRCNet's L1-style ``cd_p``: (mean d1 + mean d2) / 2 of plain
    distances; ``squared=True`` is mean d1^2 + mean d2^2. Nearest neighbours are found
    without gradient in chunks (memory O(chunk * M)); the distances to them carry it.
    """
    with torch.no_grad():
        nn_pt, nn_tp = _nearest_both(pred, truth, chunk)
    d1 = ((pred - _gather(truth, nn_pt)) ** 2).sum(-1)
    d2 = ((truth - _gather(pred, nn_tp)) ** 2).sum(-1)
    if squared:
        return d1.mean(1) + d2.mean(1)
    return 0.5 * ((d1 + 1e-12).sqrt().mean(1) + (d2 + 1e-12).sqrt().mean(1))


def _nearest_both(a: torch.Tensor, b: torch.Tensor, chunk: int):
    """Nearest-neighbour indices a -> b (B, N) and b -> a (B, M).

    On the CPU, k-d trees (scipy) are an order of magnitude faster than dense distance
    matrices; on an accelerator the chunked matrices are used.
    """
    if a.device.type == "cpu":
        an, bn = a.detach().numpy(), b.detach().numpy()
        ab = np.stack([cKDTree(bn[k]).query(an[k])[1] for k in range(len(an))])
        ba = np.stack([cKDTree(an[k]).query(bn[k])[1] for k in range(len(an))])
        return torch.from_numpy(ab).long(), torch.from_numpy(ba).long()
    ab = torch.cat([torch.cdist(a[:, i:i + chunk], b).argmin(2)
                    for i in range(0, a.shape[1], chunk)], dim=1)
    ba = torch.cat([torch.cdist(b[:, i:i + chunk], a).argmin(2)
                    for i in range(0, b.shape[1], chunk)], dim=1)
    return ab, ba


def _gather(pts: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return torch.gather(pts, 1, idx[..., None].expand(-1, -1, 3))


def loss_terms(model: ShapeCompleter, partial, complete, level, template,
               kl_weight: float) -> dict:
    """Scalar loss terms of one batch (``loss`` is the one to minimise)."""
    c = model.config
    prior_in = complete[:, torch.randperm(complete.shape[1])[: c.n_in]]
    out = model(partial, level, template, prior_in)
    terms = {
        "cd_prior": chamfer_loss(out["coarse_prior"], complete).mean(),
        "cd_coarse": chamfer_loss(out["coarse"], complete).mean(),
        "cd_fine": chamfer_loss(out["fine"], complete).mean(),
        "kl_qp": out["kl_qp"].mean(),
        "kl_p": out["kl_p"].mean(),
    }
    terms["loss"] = (terms["cd_prior"] + terms["cd_coarse"] + terms["cd_fine"]
                     + kl_weight * (terms["kl_qp"] + terms["kl_p"]))
    return terms
