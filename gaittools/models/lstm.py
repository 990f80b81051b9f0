"""LSTM gait-phase model: standardize → stacked LSTM → last hidden state → fully connected head."""

from __future__ import annotations

import torch
from torch import nn

from gaittools.conventions import WINDOW_SAMPLES
from gaittools.models._base import GaitModel


class LSTMModel(GaitModel):
    """Stacked LSTM over the 120-sample window; the top layer's last hidden state feeds a head of
    fully connected layers (``fc``), the LoRA targets of the paper ("final fully connected layers").

    Parameters
    ----------
    hidden_size : LSTM hidden units per layer.
    num_layers : stacked LSTM layers (dropout between them when > 1).
    fc_hidden : widths of the hidden fully connected layers of the head (ReLU between); the head
        ends with a Linear to the 3 targets. ``()`` means one Linear(hidden_size, 3).
    dropout : dropout between LSTM layers and before each head layer.
    window : input length in samples (100 Hz).

    Split for Stage 2: ``frozen_prefix`` = normalization + LSTM → (batch, hidden_size), the top
    layer's hidden state at the last sample; ``adapted_suffix`` = the head.
    """

    arch = "lstm"

    def __init__(self, *, hidden_size: int = 64, num_layers: int = 2,
                 fc_hidden: tuple[int, ...] | list[int] = (32,), dropout: float = 0.1,
                 window: int = WINDOW_SAMPLES):
        super().__init__(window=window)
        fc_hidden = tuple(int(w) for w in fc_hidden)
        if hidden_size < 1 or num_layers < 1 or any(w < 1 for w in fc_hidden):
            raise ValueError(
                f"lstm: hidden_size, num_layers and fc_hidden widths must be >= 1, got "
                f"hidden_size={hidden_size}, num_layers={num_layers}, fc_hidden={list(fc_hidden)}"
            )
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"lstm: dropout must be in [0, 1), got {dropout}")
        self.config = {"hidden_size": int(hidden_size), "num_layers": int(num_layers),
                       "fc_hidden": list(fc_hidden), "dropout": float(dropout),
                       "window": self.window}
        self.lstm = nn.LSTM(self.n_channels, int(hidden_size), num_layers=int(num_layers),
                            batch_first=True, dropout=float(dropout) if num_layers > 1 else 0.0)
        layers: list[nn.Module] = []
        width = int(hidden_size)
        for w in fc_hidden:
            layers += [nn.Dropout(dropout), nn.Linear(width, w), nn.ReLU()]
            width = w
        layers += [nn.Dropout(dropout), nn.Linear(width, self.n_outputs)]
        self.fc = nn.Sequential(*layers)
        self._lora_targets = tuple(f"fc.{i}" for i, m in enumerate(self.fc)
                                   if isinstance(m, nn.Linear))

    def lora_targets(self) -> list[str]:
        return list(self._lora_targets)

    def frozen_prefix(self, x: torch.Tensor) -> torch.Tensor:
        """(batch, window, 7) → (batch, hidden_size): the top LSTM layer's last hidden state."""
        self._check_window(x)
        _, (h_n, _) = self.lstm(self.norm(x))
        return h_n[-1]

    def adapted_suffix(self, h: torch.Tensor) -> torch.Tensor:
        """(batch, hidden_size) → (batch, 3)."""
        return self.fc(h)
