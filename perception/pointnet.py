"""PointNet per-point segmentation (Qi et al. 2017) for vertebra levels.

Shared per-point MLPs give local features; their max over the cloud is a global
feature that is concatenated back onto every point; a second shared MLP maps each
point's (local, global) feature to class logits. No spatial transformer: the world
frame already fixes the patient's orientation up to small pose changes, which the
training augmentation covers.
"""

from __future__ import annotations

import torch
from torch import nn


def _mlp(sizes: list[int], last_act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        last = i == len(sizes) - 2
        layers.append(nn.Conv1d(a, b, 1, bias=last and not last_act))
        if not last or last_act:
            layers += [nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class PointNetSeg(nn.Module):
    """Per-point classifier.

    Args:
        n_classes: output classes.
        in_dim: per-point input features (3 for xyz).
        local: widths of the per-point MLP before pooling; the last one is pooled.
        head: widths of the per-point MLP after concatenation.
        dropout: dropout before the last layer (training only).

    ``forward(x)``: (B, N, in_dim) float -> (B, N, n_classes) logits.
    """

    def __init__(self, n_classes: int = 6, in_dim: int = 3, local: tuple[int, ...] = (64, 64, 128),
                 global_dim: int = 256, head: tuple[int, ...] = (256, 128),
                 dropout: float = 0.3) -> None:
        super().__init__()
        if n_classes < 2 or in_dim < 1:
            raise ValueError(f"need n_classes >= 2 and in_dim >= 1, got {n_classes}, {in_dim}")
        self.config = {"n_classes": n_classes, "in_dim": in_dim, "local": list(local),
                       "global_dim": global_dim, "head": list(head), "dropout": dropout}
        self.local = _mlp([in_dim, *local])
        self.to_global = _mlp([local[-1], global_dim])
        # The first head layer acts on [local, global]; its global half is the same for
        # every point, so it is applied once per cloud and broadcast (same function as
        # a conv on the concatenation, a fraction of the cost).
        self.head_local = nn.Conv1d(local[-1], head[0], 1, bias=False)
        self.head_global = nn.Conv1d(global_dim, head[0], 1, bias=False)
        self.head = nn.Sequential(
            nn.BatchNorm1d(head[0]), nn.ReLU(inplace=True), _mlp(list(head)), nn.Dropout(dropout),
            nn.Conv1d(head[-1], n_classes, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.transpose(1, 2)  # (B, C, N)
        feat = self.local(x)
        glob = self.to_global(feat).amax(dim=2, keepdim=True)
        out = self.head(self.head_local(feat) + self.head_global(glob))
        return out.transpose(1, 2)

    def with_classes(self, n_classes: int, copy_from: int = 0) -> PointNetSeg:
        """This network with ``n_classes`` outputs, for fine-tuning onto new classes.

        The existing outputs are kept and each new one starts as a copy of class
        ``copy_from``, so the argmax (ties go to the lower index) is unchanged until
        training separates them. Modifies and returns ``self``.
        """
        old = self.head[-1]
        k = old.out_channels
        if not k <= n_classes or not 0 <= copy_from < k:
            raise ValueError(f"need n_classes >= {k} and 0 <= copy_from < {k}, got "
                             f"{n_classes}, {copy_from}")
        new = nn.Conv1d(old.in_channels, n_classes, 1).to(old.weight.device)
        with torch.no_grad():
            new.weight[:k] = old.weight
            new.bias[:k] = old.bias
            new.weight[k:] = old.weight[copy_from]
            new.bias[k:] = old.bias[copy_from]
        self.head[-1] = new
        self.config["n_classes"] = n_classes
        return self
