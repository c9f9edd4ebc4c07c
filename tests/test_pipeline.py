"""The one scan pipeline (envs.pipeline) and the one oracle level labeller
(envs.world.level_truth): what they compute, what the env, the chain and the perception
data get from them, and their errors."""

from __future__ import annotations

import numpy as np
import pytest

from completion.completer import Completer
from completion.model import ShapeCompleter
from completion.partial import RaySweep
from completion.synthetic import toy_spine
from completion.train.chain import chain_partials, sweep_poses
from envs.core import labels
from envs.core.labels import LUMBAR
from envs.pipeline import PipelineConfig, ScanPipeline, completed_points
from envs.sweep.config import SweepConfig
from envs.world.level_truth import LevelOracle
from envs.world.phantom import Phantom
from perception.levels import SACRUM, lumbar_labels
from perception.train import data

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def poses(toy_phantom):
    return sweep_poses(toy_phantom, RaySweep(step_m=0.004, y_range_m=(0.05, -0.05)))


class CountingCompleter:
    """A stand-in completer: echoes the partial and counts the calls."""

    n_in = 128

    def __init__(self) -> None:
        self.calls: list[tuple[str, ...]] = []

    def complete_many(self, clouds, levels):
        self.calls.append(tuple(levels))
        return [np.asarray(c) + [0.0, 0.0, 1e-3] for c in clouds]

    def complete_with_uncertainty(self, clouds, levels, k, generators=None):
        outs = self.complete_many(clouds, levels)
        return outs, [np.full(len(o), 1e-3 * k) for o in outs]


def test_oracle_levels_from_meshes_and_from_voxels_agree(toy_phantom):
    spine = toy_phantom.spine
    pts = np.concatenate([spine.meshes[lv].sample(300, seed=1) for lv in LUMBAR])
    truth = np.repeat(np.arange(1, 6), 300)
    by_mesh = LevelOracle(spine.meshes).predict(pts)
    assert np.mean(by_mesh == truth) > 0.97  # neighbours touch at the facets
    voxels = Phantom(toy_phantom.labels, toy_phantom.spacing_m, toy_phantom.origin_m)
    by_voxel = LevelOracle.from_phantom(voxels).predict(pts)
    assert np.mean(by_voxel == by_mesh) > 0.95
    far = LevelOracle(spine.meshes).predict(np.array([[0.0, 0.0, 1.0]]))
    assert far.tolist() == [0]
    with pytest.raises(ValueError, match="samples"):
        LevelOracle(spine.meshes, samples=0)
    with pytest.raises(ValueError, match="max_dist_m"):
        LevelOracle(spine.meshes, max_dist_m=float("nan"))


def test_pipeline_scans_completes_and_recompletes_only_what_changed(toy_phantom, poses):
    comp = CountingCompleter()
    pipe = ScanPipeline(toy_phantom, PipelineConfig(n_surface_points=1024),
                        completer=comp, oracle=LevelOracle(toy_phantom.spine.meshes))
    half = len(poses) // 2
    got = pipe.add_frames(poses[:half])
    assert 0 < got.n <= half and got.last_image is None  # the true masks need no pixels
    shown = pipe.preview(got.last_T_world_probe)[0][0]  # the last frame's, on demand
    assert shown.dtype == np.uint8 and shown.max() > 0
    first = pipe.update(np.random.default_rng(0))
    assert first.changed and set(first.changed) == set(first.levels) <= set(LUMBAR)
    for lv in first.changed:
        est = first.levels[lv]
        assert est.surface_version == 1 and est.n_points == first.crops[lv].n_level
        assert est.uncertainty_mm == pytest.approx(2.0)  # the stand-in's k = 2 draws
        # the completer saw the partial resampled to its n_in points
        np.testing.assert_allclose(est.completion_m[:, 2].mean() - 1e-3,
                                   est.partial_m[:, 2].mean(), atol=5e-3)
    pipe.add_frames(poses[half:])
    second = pipe.update()
    assert second.surface_version == 2
    unchanged = set(second.levels) - set(second.changed)
    final = pipe.finish()  # every level completed from surface 1 is completed again
    assert set(final.changed) == unchanged
    assert all(e.surface_version == 2 for e in final.levels.values())
    for lv in final.changed:  # no draws in the final pass: the old spread stays
        assert final.levels[lv].uncertainty_mm == pytest.approx(2.0)
    assert pipe.finish().changed == ()  # nothing stale any more
    pts, spread = completed_points(final)
    assert len(pts) == len(spread) == sum(len(e.completion_m) for e in final.levels.values())


def test_pipeline_runs_the_shipped_completer_and_is_deterministic(toy_phantom, poses):
    oracle, model = LevelOracle(toy_phantom.spine.meshes), ShapeCompleter.pretrained()
    runs = []
    for _ in range(2):
        pipe = ScanPipeline(toy_phantom, PipelineConfig(n_surface_points=1024),
                            completer=model, oracle=oracle)
        runs.append(pipe.scan(poses, rng=np.random.default_rng(3)))
    a, b = runs
    assert set(a.levels) == set(b.levels) and a.levels
    for lv in a.levels:
        np.testing.assert_array_equal(a.levels[lv].completion_m, b.levels[lv].completion_m)
        np.testing.assert_array_equal(a.levels[lv].spread_m, b.levels[lv].spread_m)
        assert a.levels[lv].completion_m.shape == (model.config.n_out, 3)
        assert np.all(a.levels[lv].spread_m >= 0) and a.levels[lv].spread_m.max() > 0


def test_chain_partials_are_the_pipelines_crops(toy_phantom, poses):
    sweep = RaySweep(step_m=0.004, y_range_m=(0.05, -0.05))
    parts = chain_partials(toy_phantom, sweep, n_points=1024)
    pipe = ScanPipeline(toy_phantom, PipelineConfig(slice_thickness_m=0.004,
                                                    n_surface_points=1024),
                        oracle=LevelOracle(toy_phantom.spine.meshes))
    pipe.add_frames(poses)
    est = pipe.update()
    assert set(parts) == set(est.crops)
    for lv, pts in parts.items():
        np.testing.assert_array_equal(pts, est.points_m[est.crops[lv].indices])


def test_perception_data_labels_come_from_the_oracle(toy_phantom):
    pts, cls = data.chain_sample(toy_phantom, "linear", np.random.default_rng(0), n_points=512)
    assert len(pts) == len(cls) > 100
    oracle = LevelOracle.from_phantom(toy_phantom)
    np.testing.assert_array_equal(lumbar_labels(cls), oracle.predict(pts))  # its own 4 mm
    np.testing.assert_array_equal(cls == SACRUM, oracle.bones(pts) == labels.SACRUM)


def test_env_estimate_is_the_pipelines(make_tiny_env):
    """The env keeps no shape state of its own: what it scores and observes is its
    pipeline's estimate."""
    env = make_tiny_env(protocol="linear", max_steps=3)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0, -1.0, -1.0, -1.0, 0.0], np.float32))
    est = env.unwrapped.estimate
    assert est is env.pipeline.estimate and len(est.points_m) > 0
    for lv in LUMBAR:
        assert info["levels"][lv]["seen"] == (lv in est.levels)
        if lv in est.levels:
            assert info["levels"][lv]["n_points"] == est.levels[lv].n_points
            assert info["levels"][lv]["uncertainty_mm"] == pytest.approx(
                est.levels[lv].uncertainty_mm)
    assert env.pipeline.config == env.config.pipeline()


def test_bad_settings_are_named(tiny_completer):
    with pytest.raises(ValueError, match="compound_spacing_m"):
        PipelineConfig(compound_spacing_m=0.0)
    with pytest.raises(ValueError, match="uncertainty_samples"):
        PipelineConfig(uncertainty_samples=1)
    with pytest.raises(ValueError, match="n_surface_points"):
        PipelineConfig(n_surface_points=3)
    with pytest.raises(ValueError, match="oracle"):
        ScanPipeline(None)  # neither a level classifier nor the true levels
    with pytest.raises(ValueError, match="Completer"):
        ScanPipeline(None, oracle=LevelOracle({"L1": toy_spine(0).meshes["L1"]}),
                     completer=object())
    assert isinstance(tiny_completer, Completer)
    assert isinstance(CountingCompleter(), Completer)
    with pytest.raises(ValueError, match="max_steps"):
        SweepConfig(max_steps=0)
