"""The DeepForge network (paper Table "architecture of the DeepForge").

contours (B, 3, 32) -> 3 x [Conv1D (kernel 3, padding 1: 32 points kept) + ReLU] -> (B, 32, 32)
-> GRU (hidden 16) along the 32 contour points -> (B, 32, 16) -> flatten (512)
-> concat strategy (B, 9) -> 521 -> Linear 1024, 512, 1024 (ReLU, dropout 0.1 between the linear
layers) -> Linear 1386 -> (B, 6, 21, 11). Inputs and outputs are min-max normalized (``data``).

The paper's caption also says "stride 2x2"; a stride of 2 would not keep the 32 points that the
GRU's 32 x 16 = 512 flatten needs, so the reference uses stride 1 (the shapes of its table).

Beyond the paper, two optional heads make the sensor say when it is wrong
(``NetworkConfig.contour_head``, ``scale_rank``):
- a contour head: the last linear layer also predicts the next contour s_k the camera will see
  at the end of wait k (32 more outputs, in the contour normalization), so the residual of the
  measured contour against it is a live consistency check of the model against the press;
- a scale head: from the last hidden layer, detached (the point prediction trains exactly as
  without it), a rank-``scale_rank`` linear map gives a Laplace scale per output and per
  contour point (softplus, normalized units), the spread the conformal calibration
  (``model.uncertainty``) turns into bounds with a stated coverage.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import nn

from deepforge_ros import layout

N_CONTOURS = 3  # s_{k-3}, s_{k-2}, s_{k-1}
N_STRATEGY_ROWS = 3  # strokes k-2, k-1, k
N_STRATEGY_COLS = 3  # upsetting time, wait time, transport time (stroke 1 only)
N_OUTPUTS = layout.N_CHANNELS * layout.N_ROWS * layout.N_COLS  # 1386


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture hyperparameters; the defaults are the paper's reference network.

    Attributes:
        conv_channels: output channels of the Conv1D layers over the contour points.
        kernel_size: odd Conv1D kernel; padding kernel_size // 2 keeps the 32 points.
        gru_hidden: GRU hidden size; the flatten has n_points * gru_hidden values.
        hidden_sizes: widths of the hidden linear layers (ReLU after each).
        dropout: dropout probability between linear layers (training only).
        relu_after_gru: the paper's caption puts a ReLU after "each operation"; the reference
            reading of the paper has none on the GRU's tanh-bounded output.
    """

    conv_channels: tuple[int, ...] = (8, 16, 32)
    kernel_size: int = 3
    gru_hidden: int = 16
    hidden_sizes: tuple[int, ...] = (1024, 512, 1024)
    dropout: float = 0.1
    relu_after_gru: bool = False
    contour_head: bool = False
    scale_rank: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "conv_channels", tuple(int(c) for c in self.conv_channels))
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd and >= 1, got {self.kernel_size}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not self.conv_channels or min(self.conv_channels) < 1 or self.gru_hidden < 1:
            raise ValueError("conv_channels and gru_hidden must be positive")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ValueError("hidden_sizes must be a non-empty list of positive widths")
        if self.scale_rank < 0:
            raise ValueError(f"scale_rank must be >= 0, got {self.scale_rank}")

    @property
    def has_uncertainty(self) -> bool:
        """Both heads: what the calibrated bounds and the mismatch alarm need."""
        return self.contour_head and self.scale_rank > 0

    @property
    def n_head_outputs(self) -> int:
        """Width of the last linear layer: the fields, then the next contour if predicted."""
        return N_OUTPUTS + (layout.N_CONTOUR if self.contour_head else 0)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (stored in checkpoints, loadable with weights_only).

        The optional heads appear only when present, so a paper network's dictionary (and
        the model id hashed from it) is what it was before the heads existed.
        """
        out = asdict(self)
        if not self.contour_head:
            out.pop("contour_head")
        if not self.scale_rank:
            out.pop("scale_rank")
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NetworkConfig:
        """Rebuild a configuration from ``to_dict``'s output (e.g. a checkpoint's).

        Raises:
            ValueError: an unknown key, or a value the configuration does not accept.
        """
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown architecture keys {sorted(unknown)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                                  for k, v in data.items()}
        return cls(**values)


SCALE_FLOOR = 1e-4  # smallest Laplace scale of the scale head (normalized units)


@dataclass(frozen=True)
class NetOutputs:
    """Everything the network predicts for a batch, in normalized units.

    ``contour`` and the scales are None when the network has no such head.
    """

    states: torch.Tensor  # (B, 6, 21, 11)
    contour: torch.Tensor | None = None  # (B, 32): the next contour s_k
    state_scale: torch.Tensor | None = None  # (B, 6, 21, 11) Laplace scale
    contour_scale: torch.Tensor | None = None  # (B, 32)


class DeepForgeNet(nn.Module):
    """Normalized contours (B, 3, 32) + normalized strategy (B, 9) -> normalized (B, 6, 21, 11)."""

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = config or NetworkConfig()
        c = self.config
        convs: list[nn.Module] = []
        in_channels = N_CONTOURS
        for out_channels in c.conv_channels:
            convs += [nn.Conv1d(in_channels, out_channels, c.kernel_size,
                                padding=c.kernel_size // 2), nn.ReLU()]
            in_channels = out_channels
        self.conv = nn.Sequential(*convs)
        self.gru = nn.GRU(in_channels, c.gru_hidden, batch_first=True)
        widths = [layout.N_CONTOUR * c.gru_hidden + N_STRATEGY_ROWS * N_STRATEGY_COLS,
                  *c.hidden_sizes]
        layers: list[nn.Module] = []
        for width_in, width_out in itertools.pairwise(widths):
            layers += [nn.Linear(width_in, width_out), nn.ReLU(), nn.Dropout(c.dropout)]
        layers.append(nn.Linear(widths[-1], c.n_head_outputs))
        self.head = nn.Sequential(*layers)
        n_scales = c.n_head_outputs
        self.scale: nn.Sequential | None = (
            nn.Sequential(nn.Linear(widths[-1], c.scale_rank), nn.Linear(c.scale_rank, n_scales))
            if c.scale_rank > 0 else None)

    def _joint(self, contours: torch.Tensor, strategy: torch.Tensor) -> torch.Tensor:
        features = self.conv(contours)  # (B, C, 32)
        sequence, _ = self.gru(features.transpose(1, 2))  # along the points: (B, 32, hidden)
        if self.config.relu_after_gru:
            sequence = torch.relu(sequence)
        return torch.cat((sequence.flatten(1), strategy.flatten(1)), dim=1)

    def forward(self, contours: torch.Tensor, strategy: torch.Tensor) -> torch.Tensor:
        """Predict normalized (B, 6, 21, 11) states from (B, 3, 32) contours and (B, 9) rows.

        The contours go through the 1-D convolutions and the GRU along the 32 points; its
        sequence and the strategy feed the fully connected head.
        """
        out = self.head(self._joint(contours, strategy))
        return out[:, :N_OUTPUTS].reshape(-1, *layout.STATE_SHAPE)

    def forward_all(self, contours: torch.Tensor, strategy: torch.Tensor) -> NetOutputs:
        """All heads: the states, the next contour and the Laplace scales (normalized)."""
        hidden = self.head[:-1](self._joint(contours, strategy))
        out = self.head[-1](hidden)
        states = out[:, :N_OUTPUTS].reshape(-1, *layout.STATE_SHAPE)
        contour = out[:, N_OUTPUTS:] if self.config.contour_head else None
        if self.scale is None:
            return NetOutputs(states, contour)
        scale = nn.functional.softplus(self.scale(hidden.detach())) + SCALE_FLOOR
        return NetOutputs(states, contour, scale[:, :N_OUTPUTS].reshape(-1, *layout.STATE_SHAPE),
                          scale[:, N_OUTPUTS:] if self.config.contour_head else None)


def parameter_count(network: nn.Module) -> int:
    """Number of trainable and frozen parameters (weights and biases) of a network."""
    return sum(p.numel() for p in network.parameters())


def build_network(config: NetworkConfig | None = None, seed: int = 0) -> DeepForgeNet:
    """A freshly initialized network; the same seed gives the same weights on every run.

    The global torch generator is used for the initialization (torch's layer constructors draw
    from it) and restored afterwards, so building a network does not shift a caller's stream.
    """
    state = torch.get_rng_state()
    try:
        torch.manual_seed(seed)
        return DeepForgeNet(config)
    finally:
        torch.set_rng_state(state)
