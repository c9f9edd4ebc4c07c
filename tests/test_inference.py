"""The compiled inference backend (envs.core.inference): OpenVINO against eager torch on
the three networks, weights followed after training, pickling, forks, bad settings."""

from __future__ import annotations

import copy
import multiprocessing as mp
import pickle
import threading

import numpy as np
import pytest
import torch

from completion.model import ShapeCompleter
from envs.core import inference
from envs.core.inference import CompiledNet
from perception.levels import LevelClassifier
from perception.pointnet import PointNetSeg
from perception.segmentation import BoneSegmenter
from perception.unet import UNet

needs_openvino = pytest.mark.skipif(not inference.openvino_available(),
                                    reason="openvino is not installed")


def _mlp() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.ReLU(),
                               torch.nn.Linear(16, 3)).eval()


@needs_openvino
def test_unet_and_pointnet_match_torch_at_new_shapes():
    torch.manual_seed(0)
    unet = UNet(base=4, levels=2)
    frames = (np.random.default_rng(0).random((5, 40, 56)) * 255).astype(np.uint8)
    probs = {be: BoneSegmenter(unet, device="cpu", backend=be, batch_size=3)
             .predict_proba(frames) for be in ("torch", "openvino")}
    np.testing.assert_allclose(probs["openvino"], probs["torch"], atol=1e-5)
    torch.manual_seed(0)
    net = PointNetSeg(n_classes=7)
    clouds = [np.random.default_rng(i).normal(0, 0.03, (n, 3)) for i, n in
              enumerate((300, 300, 517))]
    got = {be: LevelClassifier(net, device="cpu", backend=be) for be in ("torch", "openvino")}
    for cloud in clouds:
        np.testing.assert_allclose(got["openvino"].predict_proba(cloud),
                                   got["torch"].predict_proba(cloud), atol=1e-5)
    for a, b in zip(got["openvino"].predict_many(clouds), got["torch"].predict_many(clouds),
                    strict=True):
        np.testing.assert_array_equal(a, b)


@needs_openvino
def test_completer_matches_torch_for_any_batch_and_draws(tiny_completer):
    rng = np.random.default_rng(1)
    clouds = [rng.normal(0, 0.02, (400, 3)) + [0, 0.03 * i, 0] for i in range(3)]
    levels = ["L1", "L3", "L5"]
    out = {}
    for be in ("torch", "openvino"):
        tiny_completer.backend = be
        for b, k in ((1, 2), (3, 3)):
            gens = [torch.Generator().manual_seed(7) for _ in range(b)]
            out[be, b, k] = tiny_completer.complete_with_uncertainty(clouds[:b], levels[:b], k,
                                                                     gens)
        out[be, "many"] = tiny_completer.complete_many(clouds, levels)
    tiny_completer.backend = None
    for key in [k for k in out if k[0] == "torch"]:
        want, got = out[key], out[("openvino", *key[1:])]
        if key[1] == "many":
            for a, b in zip(got, want, strict=True):
                np.testing.assert_allclose(a, b, atol=1e-6)  # metres
            continue
        for a, b in zip(got[0] + got[1], want[0] + want[1], strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6)


@needs_openvino
def test_compiled_net_follows_weights_changed_in_place():
    net = _mlp()
    compiled = CompiledNet(net, (torch.zeros(2, 6),), [(0,)], backend="openvino")
    x = np.random.default_rng(0).normal(size=(4, 6)).astype(np.float32)
    before = compiled(x)[0]
    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    net(torch.from_numpy(x)).sum().backward()
    opt.step()
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    after = compiled(x)[0]
    assert np.abs(after - before).max() > 1e-3
    np.testing.assert_allclose(after, want, atol=1e-5)


@needs_openvino
def test_pickled_and_threaded_calls_give_the_same_outputs():
    compiled = CompiledNet(_mlp(), (torch.zeros(2, 6),), [(0,)], backend="openvino")
    xs = [np.random.default_rng(i).normal(size=(3 + i, 6)).astype(np.float32)
          for i in range(6)]
    want = [compiled(x)[0] for x in xs]
    clone = pickle.loads(pickle.dumps(compiled))
    for x, w in zip(xs, want, strict=True):
        np.testing.assert_array_equal(clone(x)[0], w)
    got: dict[int, np.ndarray] = {}

    def work(i: int) -> None:
        for _ in range(20):
            got[i] = compiled(xs[i])[0]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(xs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, w in enumerate(want):
        np.testing.assert_array_equal(got[i], w)


def _child(compiled, x, queue) -> None:
    queue.put((inference._FORKED_AFTER_START, compiled(x)[0]))


@needs_openvino
def test_a_child_forked_after_openvino_started_runs_torch():
    net = _mlp()
    compiled = CompiledNet(net, (torch.zeros(2, 6),), [(0,)], backend="openvino")
    x = np.ones((2, 6), np.float32)
    want = compiled(x)[0]  # starts OpenVINO here
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(compiled, x, queue))
    proc.start()
    forked, got = queue.get(timeout=60)
    proc.join(30)
    assert forked and not inference._FORKED_AFTER_START
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_backend_choice_and_bad_settings(monkeypatch):
    net = _mlp()
    assert CompiledNet(net, (torch.zeros(2, 6),), [(0,)], backend="torch").backend == "torch"
    monkeypatch.setattr(inference, "openvino_available", lambda: False)
    auto = CompiledNet(net, (torch.zeros(2, 6),), [(0,)], backend="auto")
    assert auto.backend == "torch"
    x = np.zeros((1, 6), np.float32)
    with torch.no_grad():
        np.testing.assert_array_equal(auto(x)[0], net(torch.from_numpy(x)).numpy())
    with pytest.raises(ValueError, match="openvino package"):
        CompiledNet(net, (torch.zeros(2, 6),), [(0,)], backend="openvino")
    with pytest.raises(ValueError, match="'onnx'"):
        CompiledNet(net, (torch.zeros(2, 6),), [(0,)], backend="onnx")
    with pytest.raises(ValueError, match="dynamic axes"):
        CompiledNet(net, (torch.zeros(2, 6),), [], backend="torch")
    with pytest.raises(ValueError, match="takes 1 inputs, got 2"):
        auto(x, x)
    monkeypatch.setenv(inference.BACKEND_ENV, "fast")
    with pytest.raises(ValueError, match="ROBOUS_INFERENCE.*'fast'"):
        CompiledNet(net, (torch.zeros(2, 6),), [(0,)])
    monkeypatch.setenv(inference.BACKEND_ENV, "torch")
    assert CompiledNet(net, (torch.zeros(2, 6),), [(0,)]).backend == "torch"
    assert ShapeCompleter().backend is None  # the default, resolved when first used


@needs_openvino
def test_thread_counts_share_one_conversion_and_a_copied_completer_runs(tiny_completer):
    compiled = CompiledNet(_mlp(), (torch.zeros(2, 6),), [(0,)], backend="openvino")
    x = np.random.default_rng(3).normal(size=(5, 6)).astype(np.float32)
    before = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 2, 1):
            torch.set_num_threads(n)
            outs.append(compiled(x)[0])
        model = compiled._model
        torch.set_num_threads(2)
        compiled(x)
        assert compiled._model is model and set(compiled._requests) == {(1, "f32"),
                                                                          (2, "f32")}
    finally:
        torch.set_num_threads(before)
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-6)
    np.testing.assert_array_equal(outs[2], outs[0])
    cloud = np.random.default_rng(4).normal(0, 0.02, (300, 3))
    tiny_completer.backend = "openvino"
    try:
        want = tiny_completer.complete_many([cloud], ["L2"])[0]
        twin = copy.deepcopy(tiny_completer)
        np.testing.assert_array_equal(twin.complete_many([cloud], ["L2"])[0], want)
        with torch.no_grad():
            twin.decoder[-1].bias += 0.01  # the copy's weights change, the original's not
        moved = twin.complete_many([cloud], ["L2"])[0]
        assert np.abs(moved - want).max() > 1e-5
        np.testing.assert_array_equal(tiny_completer.complete_many([cloud], ["L2"])[0], want)
    finally:
        tiny_completer.backend = None


@needs_openvino
@pytest.mark.slow
def test_a_learned_scan_scores_the_same_with_either_backend(tiny_env_kwargs):
    """The shipped networks through the whole learned chain: a Linear scan of one patient
    gives the same per-level scores with OpenVINO as with eager torch."""
    from envs.sweep.env import LumbarSweepEnv

    scores = {}
    for be in ("torch", "openvino"):
        completer = ShapeCompleter.pretrained()
        completer.backend = be
        kwargs = tiny_env_kwargs("learned", completer=completer,
                                 segmenter=BoneSegmenter.pretrained(device="cpu", backend=be),
                                 level_classifier=LevelClassifier.pretrained(device="cpu",
                                                                             backend=be))
        env = LumbarSweepEnv(**kwargs)
        env.reset(seed=0, options={"protocol": "linear"})
        for action in env.scripted_actions("linear"):
            _, _, term, trunc, info = env.step(action)
            if term or trunc:
                break
        scores[be] = {name: lv["cd"] for name, lv in info["levels"].items()}
        env.close()
    assert any(v is not None for v in scores["torch"].values())
    for name, cd in scores["torch"].items():
        if cd is None:
            assert scores["openvino"][name] is None
        else:
            assert scores["openvino"][name] == pytest.approx(cd, rel=1e-5, abs=1e-6)


@needs_openvino
def test_a_kept_conversion_is_reused_only_for_the_same_weights():
    x = np.ones((2, 6), np.float32)
    first = _mlp()
    a = CompiledNet(first, (torch.zeros(2, 6),), [(0,)], backend="openvino")
    want = a(x)[0]
    opt = torch.optim.SGD(first.parameters(), lr=0.5)
    first(torch.from_numpy(x)).sum().backward()
    opt.step()  # the first net's weights change in place after its conversion was kept
    moved = a(x)[0]
    twin = CompiledNet(_mlp(), (torch.zeros(2, 6),), [(0,)], backend="openvino")
    assert twin._conversion_key() == CompiledNet(_mlp(), (torch.zeros(2, 6),), [(0,)],
                                                 backend="openvino")._conversion_key()
    np.testing.assert_array_equal(twin(x)[0], want)  # the kept one, still the old weights
    assert twin._model is inference._CONVERTED[twin._conversion_key()][0]
    assert np.abs(moved - want).max() > 1e-3
    assert a._conversion_key() != twin._conversion_key()


def test_precision_choice_and_bad_settings(monkeypatch):
    net = _mlp()
    with pytest.raises(ValueError, match="precision.*'fp64'"):
        CompiledNet(net, (torch.zeros(2, 6),), [(0,)], precision="fp64")
    assert CompiledNet(net, (torch.zeros(2, 6),), [(0,)], backend="torch",
                       precision="bf16").precision == "f32"  # torch: always float32
    monkeypatch.setattr(inference, "native_bf16", lambda: True)
    ov = dict(backend="openvino") if inference.openvino_available() else dict(backend="torch")
    default = CompiledNet(net, (torch.zeros(2, 6),), [(0,)], **ov)
    fixed = CompiledNet(net, (torch.zeros(2, 6),), [(0,)], precision="f32", **ov)
    assert default.precision == fixed.precision == "f32"
    monkeypatch.setenv(inference.PRECISION_ENV, "bf16")
    want = "bf16" if ov["backend"] == "openvino" else "f32"
    assert default.precision == want and fixed.precision == "f32"  # an explicit one stays
    monkeypatch.setattr(inference, "native_bf16", lambda: False)
    assert default.precision == "f32"  # bf16 only where the CPU computes it natively
    monkeypatch.setenv(inference.PRECISION_ENV, "half")
    with pytest.raises(ValueError, match="ROBOUS_PRECISION.*'half'"):
        _ = default.precision


@needs_openvino
@pytest.mark.skipif(not inference.native_bf16(), reason="this CPU has no native bfloat16")
def test_bf16_unet_is_close_to_float32_but_not_the_same():
    """bfloat16 is really used where asked for (the outputs differ from float32), and stays
    within its rounding: the probabilities of a B-mode-like batch within 0.05."""
    torch.manual_seed(0)
    unet = UNet(base=4, levels=2)
    rng = np.random.default_rng(0)
    frames = (rng.random((6, 48, 64)) ** 3 * 255).astype(np.uint8)
    probs = {p: BoneSegmenter(unet, device="cpu", backend="openvino", precision=p)
             .predict_proba(frames) for p in ("f32", "bf16")}
    diff = np.abs(probs["bf16"] - probs["f32"])
    assert 0.0 < diff.max() < 0.05


@needs_openvino
def test_compiled_models_do_not_pin_their_threads_to_cores():
    """OpenVINO pins inference threads by default, and each single-threaded process
    then runs on the first core of its mask: a vector env's workers (or pytest-xdist's)
    all share one core. Every model CompiledNet compiles has pinning off, whatever the
    thread count."""
    net = CompiledNet(_mlp(), (torch.zeros(2, 6),), [(0,)], backend="openvino")
    x = np.zeros((3, 6), np.float32)
    for threads in (1, 2):
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            net(x)
            compiled = net._request().get_compiled_model()
        finally:
            torch.set_num_threads(before)
        assert compiled.get_property("ENABLE_CPU_PINNING") is False
        assert compiled.get_property("INFERENCE_NUM_THREADS") == threads
