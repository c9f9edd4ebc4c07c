"""The Gymnasium env ``RoboUS/LumbarSweep-v1``: :class:`envs.sweep.env.LumbarSweepEnv`.

- :mod:`~envs.sweep.config`: ``SweepConfig``, every setting in one frozen dataclass;
- :mod:`~envs.sweep.actions`: the action vector, scripted trajectories as actions;
- :mod:`~envs.sweep.observation`: the observation vector and ``info``;
- :mod:`~envs.sweep.maps`: the top-down maps of the observation;
- :mod:`~envs.sweep.components`: the shipped networks, loaded with clear errors;
- :mod:`~envs.sweep.render`: the ``rgb_array`` frame (B-mode with overlay, 3D view).
"""
