"""Training data and trainers of the perception networks (above the scan pipeline and the
env, whose clouds they learn from).

- :mod:`~perception.train.data`: B-mode frames and labelled surface clouds from the
  simulator (freehand poses, protocol sweeps through the scan pipeline, env episodes,
  ray casts);
- :mod:`~perception.train.segmentation`: ``python -m perception.train.segmentation``
  (U-Net);
- :mod:`~perception.train.levels`: ``python -m perception.train.levels`` (PointNet);
- :mod:`~perception.train.common`: the shared training loop, caching and provenance.
"""
