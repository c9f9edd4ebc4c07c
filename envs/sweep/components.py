"""The learned stages of the env: injected, or the shipped weights (with a clear error
when those are missing)."""

from __future__ import annotations

from completion.model import ShapeCompleter
from completion.uncertainty import ErrorModel
from envs.core.io import WeightsError
from envs.pipeline import check_stages
from perception.levels import LevelClassifier
from perception.segmentation import BoneSegmenter


def _load(what: str, kwarg: str, loader):
    try:
        return loader()
    except WeightsError as exc:
        raise WeightsError(f"LumbarSweepEnv needs the trained {what}: {exc}. Train it, "
                           f"or pass {kwarg}=... (any object with the same "
                           f"methods).") from exc


def load_components(perception: str, device: str, segmenter=None, level_classifier=None,
                    completer=None):
    """(segmenter, level_classifier, completer): the given ones, else the shipped ones;
    the learned perception stages only for ``perception="learned"``."""
    if completer is None:
        completer = _load("shape-completion network", "completer",
                          lambda: ShapeCompleter.pretrained().to(device))
    if perception == "learned":
        if segmenter is None:
            segmenter = _load("bone segmentation U-Net", "segmenter",
                              lambda: BoneSegmenter.pretrained(device=device))
        if level_classifier is None:
            level_classifier = _load("vertebra level PointNet", "level_classifier",
                                     lambda: LevelClassifier.pretrained(device=device))
    check_stages(segmenter=segmenter, level_classifier=level_classifier, completer=completer)
    return segmenter, level_classifier, completer


def load_error_model(error_model=None) -> ErrorModel | None:
    """The given :class:`completion.uncertainty.ErrorModel`; None: the shipped fit;
    False: none (the pipeline reports the network's raw spread)."""
    if error_model is False:
        return None
    if error_model is None:
        return _load("completion error model", "error_model", ErrorModel.pretrained)
    if not isinstance(error_model, ErrorModel):
        raise ValueError(f"error_model must be a completion.uncertainty.ErrorModel, got "
                         f"{type(error_model).__name__}")
    return error_model
