"""Training and evaluation of the shape-completion network (above the scan pipeline,
whose partial clouds :mod:`~completion.train.chain` provides).

- :mod:`~completion.train.trainer`: ``python -m completion.train``;
- :mod:`~completion.train.chain`: partial clouds from the simulated imaging chain;
- :mod:`~completion.train.evaluate`: ``python -m completion.train.evaluate``, per-level
  tables and figures.
"""
