"""Encoders and heads of the expert policies (paper Sec. V-B).

Every encoder maps its expert's input to a flat feature vector; the actor and the critic are two
separate MLPs on that vector. Images arrive as uint8 ``[B, H, W, C]`` (as the env and the datasets
store them) and are scaled to [0, 1] here; low-dimensional inputs are normalised by the policy.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

# The functional form of each layer type a Chain holds: what the layer's own forward computes.
_LAYER_FUNCTIONS: dict[type[nn.Module], Callable[[nn.Module, torch.Tensor], torch.Tensor]] = {
    nn.Linear: lambda m, x: F.linear(x, m.weight, m.bias),
    nn.Conv1d: lambda m, x: m._conv_forward(x, m.weight, m.bias),
    nn.Conv2d: lambda m, x: m._conv_forward(x, m.weight, m.bias),
    nn.Tanh: lambda m, x: torch.tanh(x),
    nn.ReLU: lambda m, x: torch.relu(x),
    nn.Flatten: lambda m, x: x.flatten(m.start_dim, m.end_dim),
}


class Chain(nn.Sequential):
    """An ``nn.Sequential`` that applies its layers' functions without calling each layer as a module.

    The rollouts and the evaluations run these networks at a batch of one, where a module call per
    layer is a fifth of a small layer's time (``benchmarks/decision_cost.py``). The same kernels
    run on the same tensors, so the outputs and gradients are those of ``nn.Sequential`` bit for
    bit, and the parameter names are the same (checkpoints load either way). Layers of another type
    are called as modules.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for m in self:
            f = _LAYER_FUNCTIONS.get(type(m))
            x = f(m, x) if f is not None else m(x)
        return x


def mlp(in_dim: int, hidden: list[int], out_dim: int | None = None, act: type[nn.Module] = nn.Tanh) -> Chain:
    """Linear layers with ``act`` between them; a final linear layer to ``out_dim`` if given."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), act()]
        d = h
    if out_dim is not None:
        layers.append(nn.Linear(d, out_dim))
    return Chain(*layers)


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
        self.conv = Chain(
            nn.Conv1d(in_channels, c1, kernel_size=8, stride=4),
            nn.Tanh(),
            nn.Conv1d(c1, c2, kernel_size=4, stride=2),
            nn.Tanh(),
            nn.Conv1d(c2, c3, kernel_size=3, stride=1),
            nn.Tanh(),
            nn.Flatten(),
        )
        self.proj = Chain(nn.Linear(out_features(self.conv, in_channels, beams), embed), nn.Tanh())
        self.out_dim = embed

    def forward(self, scan: torch.Tensor) -> torch.Tensor:  # [B, beams] or [B, channels, beams], normalised
        return self.proj(self.conv(scan.unsqueeze(1) if scan.dim() == 2 else scan))


class NatureCNN(nn.Module):
    """The picking expert's image encoder: the DQN "Nature" CNN (Mnih et al. 2015) on 84x84x3."""

    def __init__(self, image_shape: tuple[int, int, int] = (84, 84, 3), embed: int = 512):
        super().__init__()
        h, w, c = image_shape
        self.conv = Chain(
            nn.Conv2d(c, 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.proj = Chain(nn.Linear(out_features(self.conv, c, h, w), embed), nn.ReLU())
        self.out_dim = embed

    def forward(self, image: torch.Tensor) -> torch.Tensor:  # uint8 [B, H, W, C]
        x = image.permute(0, 3, 1, 2).float().div_(255.0)
        return self.proj(self.conv(x))
