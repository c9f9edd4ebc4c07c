"""Probabilistic vertebra shape completion from ultrasound-like partial point clouds.

Modules (the stages; :mod:`completion.train` holds the trainers, above the pipeline):
    completer  the ``Completer`` protocol the scan pipeline asks of a completion network
    model      ``ShapeCompleter`` (VRCNet-style) with ``complete_many``,
               ``complete_with_uncertainty``, ``sample``, ``pretrained``; its loss
    metrics    the paper's Chamfer / EMD / F1 (normalised units), millimetre versions and
               the per-level figures of the env
    partial    ultrasound-aware ray casting of partial clouds, resampling
    dataset    training pairs from synthetic spines, cached outside the repository
    refine     ``finetune_patient``: patient-specific refinement from a CT
    baselines  the partial itself and an ICP-fitted mean-shape template
    synthetic  a crude primitive-union spine for tests
"""
