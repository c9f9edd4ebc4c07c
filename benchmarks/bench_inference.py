"""Inference backends side by side: eager torch against OpenVINO (envs.core.inference) for
the three networks, on the shapes one env step feeds them, on one core.

    python -m benchmarks.bench_inference [--out results/bench] [--repeats 5]

Figures per network (``unet``: a batch of 16 frames of the env's 128 x 128 probe;
``pointnet``: 4096 surface points; ``completion_bK``: K levels completed with two
posterior draws, the env's setting, ICP excluded): ``torch_ms`` and ``openvino_ms``
(median call), ``speedup`` (their ratio, same run) and ``max_abs_diff`` between the
two backends' outputs (U-Net: probability; PointNet: class probability; completion:
metres). Where the CPU computes bfloat16 natively, the U-Net and the PointNet also run
through OpenVINO in bfloat16: ``openvino_bf16_ms``, ``bf16_speedup`` (over OpenVINO in
float32) and ``bf16_max_abs_diff`` (from float32); the completion network always runs
float32. The shipped weights are used where present, else fresh seeded networks (the
cost does not depend on the weights); ``fresh`` lists those.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before NumPy loads its BLAS

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks._common import (  # noqa: E402
    env_var,
    median_time,
    parse_args,
    pretrained_or_fresh,
    write_report,
)
from completion.model import ShapeCompleter  # noqa: E402
from envs.core.inference import PRECISION_ENV, native_bf16, openvino_available  # noqa: E402
from envs.world.us_probe import env_probe  # noqa: E402
from perception.levels import LevelClassifier  # noqa: E402
from perception.segmentation import BoneSegmenter  # noqa: E402

BACKENDS = ("torch", "openvino")


def _load(cls, fresh: list[str], **kw):
    net, is_fresh = pretrained_or_fresh(cls, **kw)
    if is_fresh:
        fresh.append(cls.__name__)
    return net


def _max_diff(a: list, b: list) -> float:
    return max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
               for x, y in zip(a, b, strict=True))


def _compare(name: str, calls: dict, repeats: int) -> dict:
    """Median ms per backend of ``calls[backend]()`` and the largest output difference;
    with a ``"bf16"`` call (OpenVINO in bfloat16) also its time and difference."""
    outs = {be: fn() for be, fn in calls.items()}
    ms = {be: 1e3 * median_time(fn, repeats=repeats, warmup=1) for be, fn in calls.items()}
    row = {"torch_ms": ms["torch"], "openvino_ms": ms["openvino"],
           "speedup": ms["torch"] / ms["openvino"],
           "max_abs_diff": _max_diff(outs["torch"], outs["openvino"])}
    if "bf16" in calls:
        row.update(openvino_bf16_ms=ms["bf16"], bf16_speedup=ms["openvino"] / ms["bf16"],
                   bf16_max_abs_diff=_max_diff(outs["openvino"], outs["bf16"]))
    print(name, {k: (f"{v:.1e}" if k.endswith("max_abs_diff") else round(v, 2))
                 for k, v in row.items()})
    return row


def main() -> int:
    args = parse_args(__doc__.splitlines()[0])
    if not openvino_available():
        raise SystemExit("openvino is not installed: nothing to compare")
    torch.set_num_threads(1)
    bf16 = native_bf16()
    rng = np.random.default_rng(0)
    fresh: list[str] = []
    figures: dict = {}
    h, w = env_probe().image_shape
    frames = (rng.random((16, h, w)) ** 3 * 255).astype(np.uint8)
    segs = {be: _load(BoneSegmenter, fresh, device="cpu", backend=be, precision="f32")
            for be in BACKENDS}
    if bf16:
        segs["bf16"] = _load(BoneSegmenter, fresh, device="cpu", backend="openvino",
                             precision="bf16")
    figures["unet"] = _compare("unet", {be: (lambda s=s: list(s.predict_proba(frames)))
                                        for be, s in segs.items()}, args.repeats)
    cloud = rng.normal(0.0, [0.03, 0.1, 0.02], (4096, 3))
    lcs = {be: _load(LevelClassifier, fresh, device="cpu", backend=be) for be in BACKENDS}

    def classify(c: LevelClassifier, precision: str) -> list:
        with env_var(PRECISION_ENV, precision):  # the PointNet follows ROBOUS_PRECISION
            return [c.predict_proba(cloud)]

    calls = {be: (lambda c=c: classify(c, "f32")) for be, c in lcs.items()}
    if bf16:
        calls["bf16"] = lambda: classify(lcs["openvino"], "bf16")
    figures["pointnet"] = _compare("pointnet", calls, args.repeats)
    completer = _load(ShapeCompleter, fresh)
    levels = ["L1", "L2", "L3"]
    partials = [rng.normal(0.0, [0.02, 0.015, 0.01], (2048, 3)) + [0.0, 0.035 * i, 0.0]
                for i in range(len(levels))]
    # ICP runs before the network and is the same for both backends: fit once, then
    # time the network calls on the prepared batch.
    for k in (1, 2, 3):
        norms, x, idx, tpl = completer._batch(partials[:k], levels[:k])
        eps = torch.randn(2 * k, completer.config.z_dim, generator=torch.Generator()
                          .manual_seed(0))

        def call(be: str, x=x, idx=idx, tpl=tpl, eps=eps):
            completer.backend = be
            with completer._inference():
                return list(completer._run_graph(x, idx, tpl, eps))

        outs = _compare(f"completion_b{k}", {be: (lambda be=be: call(be)) for be in BACKENDS},
                        args.repeats)
        # The difference in metres: units are metres times the normalisation's scale.
        outs["max_abs_diff"] /= float(min(n.scale_per_m for n in norms))
        figures[f"completion_b{k}"] = outs
    completer.backend = None
    figures["fresh"] = sorted(set(fresh))
    figures["native_bf16"] = bf16
    print("wrote", write_report("inference", figures, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
