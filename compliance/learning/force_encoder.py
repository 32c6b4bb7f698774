"""Force-history token: a small 1-D CNN over the trailing 500 ms of wrench, and its training augmentation."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ForceHistoryEncoder(nn.Module):
    """Conv1d(6->32, k5) ReLU Conv1d(32->64, k5) ReLU, average pool over time, Linear(64 -> out_dim).

    Input (B, T, 6) wrench samples (oldest first, already standardised per axis), T >= 9;
    output (B, out_dim), one token.
    """

    def __init__(self, out_dim: int, in_channels: int = 6, hidden: int = 32, channels: int = 64, kernel: int = 5):
        super().__init__()
        if out_dim < 1:
            raise ValueError(f"out_dim: expected >= 1, found {out_dim}")
        self.in_channels = in_channels
        self.kernel = kernel
        self.conv = nn.Sequential(
            nn.Conv1d(in_channels, hidden, kernel),
            nn.ReLU(),
            nn.Conv1d(hidden, channels, kernel),
            nn.ReLU(),
        )
        self.proj = nn.Linear(channels, out_dim)

    def forward(self, force: Tensor) -> Tensor:
        if force.ndim != 3 or force.shape[-1] != self.in_channels:
            raise ValueError(
                f"force: expected shape (B, T, {self.in_channels}), found {tuple(force.shape)}"
            )
        if force.shape[1] < 2 * (self.kernel - 1) + 1:
            raise ValueError(
                f"force: expected T >= {2 * (self.kernel - 1) + 1} samples, found {force.shape[1]}"
            )
        h = self.conv(force.transpose(1, 2))  # (B, C, T')
        return self.proj(h.mean(dim=2))


def augment_force_history(
    force: Tensor,
    dropout_p: float,
    bias_max: float,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Training augmentation of a raw force history (B, T, 6) in N | N m.

    Adds one constant wrench bias per sample, each axis U(-bias_max, bias_max) (an uncompensated
    sensor offset is constant over 500 ms), and draws a keep flag per sample that is False with
    probability ``dropout_p`` (the caller zeroes the token). Returns (biased force (B, T, 6), keep (B,) bool).
    """
    if not 0.0 <= dropout_p <= 1.0:
        raise ValueError(f"dropout_p: expected a probability in [0, 1], found {dropout_p}")
    if bias_max < 0:
        raise ValueError(f"bias_max: expected >= 0, found {bias_max}")
    b = force.shape[0]
    device = force.device
    u = torch.rand((b, 1, force.shape[-1]), generator=generator, device=device, dtype=force.dtype)
    biased = force + (2.0 * u - 1.0) * bias_max
    keep = torch.rand((b,), generator=generator, device=device) >= dropout_p
    return biased, keep
