"""The ground floor, imported by every layer and importing none of them.

- :mod:`envs.core.labels`: the label table of the phantom volumes (VerSe vertebra
  labels, soft tissue), ``LUMBAR``.
- :mod:`envs.core.io`: atomic file writes, weights saving / loading with a clear error,
  the weights manifest, the cache folder.
- :mod:`envs.core.geometry`: rigid and similarity fits (Umeyama, ICP), rotations, the
  one farthest point sampler, evenly spread surface samples.
- :mod:`envs.core.timing`: wall time per pipeline stage.
"""
