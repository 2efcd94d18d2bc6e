"""The networks: the paper's attention CNN (REMNet-style, 2D convolutions) and the FFNN baseline.

Input: a window of T samples × C channels, standardised, oldest first, shape (B, T, C).
Output: the standardised pose change δx = (dx, dy, dθ), shape (B, 3). Choices the paper leaves
open are explained in docs/model.md. The configuration (ModelConfig) and the parameter layout live in
common/learning/config.py, without torch, for the robot's torch-free inference (common/learning/onnx_graph.py).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from odomlearn.common.learning.config import ModelConfig, correction_mask, reduced_length, tensor_shapes

__all__ = ["ModelConfig", "OdomNet", "FFNN", "TorchNet", "build_model", "parameter_count", "tensor_shapes"]


class SqueezeExcitation(nn.Module):
    """Channel attention (Hu et al. 2018): pool over T and C, bottleneck F/R, sigmoid weights."""

    def __init__(self, filters: int, ratio: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(filters, max(1, filters // ratio))
        self.fc2 = nn.Linear(max(1, filters // ratio), filters)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, F, T, C)
        w = x.mean(dim=(2, 3))
        w = torch.sigmoid(self.fc2(torch.relu(self.fc1(w))))
        return x * w[:, :, None, None]


class Residual(nn.Module):
    """x + SE(ReLU(conv_K×1(x))): the residual block of an RRM."""

    def __init__(self, filters: int, kernel: int, ratio: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(filters, filters, (kernel, 1), padding=(kernel // 2, 0))
        self.se = SqueezeExcitation(filters, ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.se(torch.relu(self.conv(x)))


class Reduction(nn.Module):
    """Halves T: a K×1 and a 1×1 convolution, both with stride 2 in time, summed."""

    def __init__(self, filters: int, kernel: int) -> None:
        super().__init__()
        self.wide = nn.Conv2d(filters, filters, (kernel, 1), stride=(2, 1), padding=(kernel // 2, 0))
        self.narrow = nn.Conv2d(filters, filters, (1, 1), stride=(2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.wide(x) + self.narrow(x))


class OdomNet(nn.Module):
    """The paper's model: conv(K×1, F) → N × [Red(Res(·))] → flatten → dropout → dense(3)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.stem = nn.Conv2d(1, cfg.F, (cfg.K, 1), padding=(cfg.K // 2, 0))
        self.rrms = nn.Sequential(
            *[nn.Sequential(Residual(cfg.F, cfg.K, cfg.R), Reduction(cfg.F, cfg.K)) for _ in range(cfg.N)]
        )
        self.dropout = nn.Dropout(cfg.dropout)
        self.head = nn.Linear(reduced_length(cfg) * cfg.C * cfg.F, 3)

    @property
    def output(self) -> nn.Linear:
        """The dense layer that gives the three outputs."""
        return self.head

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, T, C)
        f = torch.relu(self.stem(x.unsqueeze(1)))  # (B, F, T, C): channels kept apart from filters
        f = self.rrms(f)
        return self.head(self.dropout(f.flatten(1)))


class FFNN(nn.Module):
    """Baseline MLP on the flattened T×C window (stands in for Zhang et al. 2021)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        width = cfg.T * cfg.C
        for _ in range(cfg.layers):
            layers += [nn.Linear(width, cfg.hidden), nn.ReLU()]
            width = cfg.hidden
        layers += [nn.Dropout(cfg.dropout), nn.Linear(width, 3)]
        self.net = nn.Sequential(*layers)

    @property
    def output(self) -> nn.Linear:
        """The dense layer that gives the three outputs."""
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        return last

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.flatten(1))


ARCHITECTURES: dict[str, type[OdomNet] | type[FFNN]] = {"remnet2d": OdomNet, "ffnn": FFNN}


def build_model(cfg: ModelConfig | None = None, seed: int | None = 0) -> nn.Module:
    cfg = (cfg or ModelConfig()).check()
    if seed is not None:
        torch.manual_seed(seed)
    model = ARCHITECTURES[cfg.arch](cfg)
    if cfg.prior != "none":
        # Start as the prior exactly: the correction is learned from zero.
        nn.init.zeros_(model.output.weight)
        nn.init.zeros_(model.output.bias)
    return model


class CorrectionLoss(nn.Module):
    """The paper's mean absolute error, over the components the network corrects (correction_mask):
    with every component it is torch.nn.L1Loss; with heading "gyro" dθ is left out."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.mask = torch.tensor(correction_mask(cfg))

    def forward(self, out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return (torch.abs(out - target) * self.mask).sum() / (self.mask.sum() * len(out))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


class TorchNet:
    """The torch backend of common/learning/predictor.Predictor: standardised (B, T, C) float32 windows
    in, standardised (B, 3) float32 outputs out, in eval mode under inference_mode."""

    name = "torch"

    def __init__(self, model: nn.Module, threads: int | None = None) -> None:
        if threads is not None:
            torch.set_num_threads(threads)
        self.model = model.eval()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.model(torch.from_numpy(x)).numpy()
