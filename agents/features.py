"""The features extractor of the PPO policy: a small CNN over the top-down maps and an
MLP over the vector, concatenated (stable-baselines3 ``BaseFeaturesExtractor``).

Input: the :class:`envs.sweep.env.LumbarSweepEnv` observation, ``"maps"`` (B, 4, H, W)
scaled to [0, 1] by stable-baselines3 (uint8 image space) and ``"vector"`` (B, 22) in
[-1, 1]. Output: (B, ``cnn_dim + mlp_dim``) features.
"""

from __future__ import annotations

import gymnasium as gym
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


class SweepFeatures(BaseFeaturesExtractor):
    """CNN (three strided 3x3/5x5 convolutions, 16-32-32 channels) over the maps, MLP
    (one hidden layer) over the vector.

    Args:
        observation_space: the env's ``Dict`` space with ``"maps"`` and ``"vector"``.
        cnn_dim: features from the maps.
        mlp_dim: features from the vector.
    """

    def __init__(self, observation_space: gym.spaces.Dict, cnn_dim: int = 128,
                 mlp_dim: int = 64) -> None:
        for key in ("maps", "vector"):
            if key not in observation_space.spaces:
                raise ValueError(f"SweepFeatures needs a Dict space with 'maps' and 'vector', "
                                 f"got keys {list(observation_space.spaces)}")
        super().__init__(observation_space, features_dim=cnn_dim + mlp_dim)
        c, h, w = observation_space["maps"].shape
        self.cnn = nn.Sequential(
            nn.Conv2d(c, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Flatten())
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, c, h, w)).shape[1]
        self.cnn_head = nn.Sequential(nn.Linear(n_flat, cnn_dim), nn.ReLU())
        n_vec = observation_space["vector"].shape[0]
        self.mlp = nn.Sequential(nn.Linear(n_vec, mlp_dim), nn.ReLU(),
                                 nn.Linear(mlp_dim, mlp_dim), nn.ReLU())

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        maps = self.cnn_head(self.cnn(observations["maps"].float()))
        return torch.cat([maps, self.mlp(observations["vector"].float())], dim=1)
