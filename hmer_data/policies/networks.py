"""Encoders and heads of the expert policies (paper Sec. V-B).

Every encoder maps its expert's input to a flat feature vector; the actor and the critic are two
separate MLPs on that vector. Images arrive as uint8 ``[B, H, W, C]`` (as the env and the datasets
store them) and are scaled to [0, 1] here; low-dimensional inputs are normalised by the policy.
"""

from __future__ import annotations

import torch
from torch import nn


def mlp(in_dim: int, hidden: list[int], out_dim: int | None = None, act: type[nn.Module] = nn.Tanh) -> nn.Sequential:
    """Linear layers with ``act`` between them; a final linear layer to ``out_dim`` if given."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), act()]
        d = h
    if out_dim is not None:
        layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def out_features(module: nn.Module, *shape: int, dtype: torch.dtype = torch.float32) -> int:
    with torch.no_grad():
        return int(module(torch.zeros(1, *shape, dtype=dtype)).shape[-1])


class LidarCNN(nn.Module):
    """The navigation expert's 1D-CNN over the scan: kernels 8/4/3, strides 4/2/1, Tanh.

    Several scans of the same beams (the raw scan and the moving-obstacle scan) are its channels.

    The flattened map (64 channels x 41 positions for 360 beams) is projected to ``embed`` features.
    """

    def __init__(self, beams: int = 360, channels: tuple[int, int, int] = (32, 64, 64), embed: int = 256, in_channels: int = 1):
        super().__init__()
        c1, c2, c3 = channels
        self.conv = nn.Sequential(
            nn.Conv1d(in_channels, c1, kernel_size=8, stride=4),
            nn.Tanh(),
            nn.Conv1d(c1, c2, kernel_size=4, stride=2),
            nn.Tanh(),
            nn.Conv1d(c2, c3, kernel_size=3, stride=1),
            nn.Tanh(),
            nn.Flatten(),
        )
        self.proj = nn.Sequential(nn.Linear(out_features(self.conv, in_channels, beams), embed), nn.Tanh())
        self.out_dim = embed

    def forward(self, scan: torch.Tensor) -> torch.Tensor:  # [B, beams] or [B, channels, beams], normalised
        return self.proj(self.conv(scan.unsqueeze(1) if scan.dim() == 2 else scan))


class NatureCNN(nn.Module):
    """The picking expert's image encoder: the DQN "Nature" CNN (Mnih et al. 2015) on 84x84x3."""

    def __init__(self, image_shape: tuple[int, int, int] = (84, 84, 3), embed: int = 512):
        super().__init__()
        h, w, c = image_shape
        self.conv = nn.Sequential(
            nn.Conv2d(c, 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.proj = nn.Sequential(nn.Linear(out_features(self.conv, c, h, w), embed), nn.ReLU())
        self.out_dim = embed

    def forward(self, image: torch.Tensor) -> torch.Tensor:  # uint8 [B, H, W, C]
        x = image.permute(0, 3, 1, 2).float().div_(255.0)
        return self.proj(self.conv(x))
