"""The networks: the paper's attention CNN (REMNet-style, 2D convolutions) and the FFNN baseline.

Input: a window of T samples × C channels, standardised, oldest first, shape (B, T, C).
Output: the standardised pose change δx = (dx, dy, dθ), shape (B, 3). Choices the paper leaves
open are explained in docs/model.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import torch
from torch import nn

from odomlearn.common.learning.prior import PRIORS
from odomlearn.common.odometry.robot import RobotDescription, default_robot


@dataclass(frozen=True)
class ModelConfig:
    arch: str = "remnet2d"  # or "ffnn"
    T: int = 10  # window length (samples)
    C: int = 8  # input channels
    F: int = 64  # convolution filters
    N: int = 2  # residual reduction modules
    R: int = 4  # squeeze-and-excitation ratio
    K: int = 3  # temporal kernel size
    dropout: float = 0.1  # before the final dense layer
    hidden: int = 256  # FFNN hidden units per layer
    layers: int = 3  # FFNN hidden layers
    prior: str = "gyro_wheel"  # what the output corrects (common/learning/prior.py); "none" = the paper's direct δx
    # The robot's effective track [m] and sample period [s], for the prior: from the robot description
    # (ModelConfig.for_robot); the default is the default robot's. The snapshot carries them.
    track_eff: float = field(default_factory=lambda: default_robot().track_eff)
    dt: float = field(default_factory=lambda: default_robot().sample_period)

    @classmethod
    def for_robot(cls, robot: RobotDescription, **kw) -> ModelConfig:
        return cls(track_eff=robot.track_eff, dt=robot.sample_period, **kw)

    def to_dict(self) -> dict[str, int | float | str]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown architecture fields: {sorted(unknown)}")
        return cls(**d)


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
        t = cfg.T
        for _ in range(cfg.N):
            t = (t - 1) // 2 + 1  # stride-2 output length with "same"-style padding
        self.dropout = nn.Dropout(cfg.dropout)
        self.head = nn.Linear(t * cfg.C * cfg.F, 3)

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
    cfg = cfg or ModelConfig()
    if cfg.arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {cfg.arch!r}; known: {sorted(ARCHITECTURES)}")
    if cfg.prior not in PRIORS:
        raise ValueError(f"unknown prior {cfg.prior!r}; known: {PRIORS}")
    if seed is not None:
        torch.manual_seed(seed)
    model = ARCHITECTURES[cfg.arch](cfg)
    if cfg.prior != "none":
        # Start as the prior exactly: the correction is learned from zero.
        nn.init.zeros_(model.output.weight)
        nn.init.zeros_(model.output.bias)
    return model


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
