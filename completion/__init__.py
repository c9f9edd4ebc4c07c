"""Probabilistic vertebra shape completion from ultrasound-like partial point clouds.

Modules:
    metrics    the paper's Chamfer / EMD / F1 (normalised units) and millimetre versions
    partial    ultrasound-aware ray casting of partial clouds, complete-surface sampling
    chain      partial clouds from the simulated imaging chain (B-mode masks, compounding)
    dataset    training pairs from synthetic spines, cached outside the repository
    model      ``ShapeCompleter`` (VRCNet-style) with ``complete``, ``sample``, ``pretrained``
    train      ``python -m completion.train``
    refine     ``finetune_patient``: patient-specific refinement from a CT
    baselines  the partial itself and an ICP-fitted mean-shape template
    evaluate   ``python -m completion.train.evaluate``: per-level tables and figures
    synthetic  a crude primitive-union spine for tests
"""
