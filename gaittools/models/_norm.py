"""Per-channel input standardization stored inside the model, so a checkpoint is self-contained."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from gaittools.conventions import CHANNELS, N_CHANNELS


def _as_channel_vector(value, *, name: str, n_channels: int) -> torch.Tensor:
    """Validate a per-channel statistic and return it as a float32 tensor of shape (n_channels,)."""
    arr = np.asarray(value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value,
                     dtype=np.float64)
    if arr.shape != (n_channels,):
        raise ValueError(
            f"set_normalization: {name} must be a {n_channels}-vector in channel order "
            f"{CHANNELS[:n_channels]}, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"set_normalization: {name} has non-finite entries: {arr.tolist()}")
    return torch.as_tensor(arr, dtype=torch.float32)


class ChannelStandardize(nn.Module):
    """``(x - mean) / std`` per channel on the last axis; statistics are buffers (saved, not trained).

    Units: ``mean`` and ``std`` are in each channel's unit (conventions.CHANNEL_UNITS: acc m/s²,
    gyro rad/s, pitch rad); the output is dimensionless. Until :meth:`set` is called the layer is
    the identity (mean 0, std 1).
    """

    def __init__(self, n_channels: int = N_CHANNELS):
        super().__init__()
        self.n_channels = int(n_channels)
        self.register_buffer("mean", torch.zeros(self.n_channels))
        self.register_buffer("std", torch.ones(self.n_channels))

    def set(self, mean, std) -> "ChannelStandardize":
        """Store per-channel ``mean`` and ``std`` (array-likes of length n_channels, std > 0)."""
        m = _as_channel_vector(mean, name="mean", n_channels=self.n_channels)
        s = _as_channel_vector(std, name="std", n_channels=self.n_channels)
        if torch.any(s <= 0):
            raise ValueError(f"set_normalization: std must be > 0 for every channel, got {s.tolist()}")
        with torch.no_grad():
            self.mean.copy_(m.to(self.mean.device))
            self.std.copy_(s.to(self.std.device))
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def extra_repr(self) -> str:
        return f"n_channels={self.n_channels}"
