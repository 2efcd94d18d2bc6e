"""The model's configuration and its parameter layout, without torch.

Everything that must run on a robot without torch (snapshot verification, the ONNX Runtime backend,
the inference service) needs to know the architecture: its settings (ModelConfig) and the names and
shapes of its tensors (tensor_shapes). The torch networks (common/learning/model.py) are built from the
same ModelConfig, and a test checks that their state_dict matches tensor_shapes() for both
architectures.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from odomlearn.common.learning.prior import PRIORS
from odomlearn.common.odometry.robot import RobotDescription, default_robot

ARCHS = ("remnet2d", "ffnn")
INPUTS = ("bias_compensated", "raw")
HEADINGS = ("gyro", "learned", "auto")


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
    # What the window holds: "bias_compensated" = every sample's wz minus the shared gyro-bias estimate
    # (common/odometry/gyro_bias.py) at that sample, as the trainer and inference compute it live;
    # "raw" = the sensor values (before the shared gyro-bias handling). The snapshot carries it:
    # inference compensates the same.
    inputs: str = "bias_compensated"
    # Who owns the heading change: "gyro" = the (compensated) gyro's wz·dt of the gyro_wheel prior, the
    # network corrects dx, dy only (its dθ output row stays zero: the loss leaves it out, correction_mask);
    # "learned" = the network corrects dθ too (the paper); "auto" = the network learns the dθ correction
    # and each snapshot says which heading the data supports (common/learning/online.py, HeadingChoice):
    # "gyro" (its dθ row zeroed) or "learned". docs/model.md, "Gyro bias" and "Heading, per robot".
    heading: str = ""  # "" = the prior's default: "auto" with the gyro_wheel prior, else "learned"
    # The robot's effective track [m] and sample period [s], for the prior: from the robot description
    # (ModelConfig.for_robot); the default is the default robot's. The snapshot carries them.
    track_eff: float = field(default_factory=lambda: default_robot().track_eff)
    dt: float = field(default_factory=lambda: default_robot().sample_period)

    def __post_init__(self) -> None:
        if not self.heading:
            object.__setattr__(self, "heading", "auto" if self.prior == "gyro_wheel" else "learned")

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

    def check(self) -> ModelConfig:
        """Raises ValueError for settings no network can be built from; returns self."""
        if self.arch not in ARCHS:
            raise ValueError(f"unknown architecture {self.arch!r}; known: {sorted(ARCHS)}")
        if self.prior not in PRIORS:
            raise ValueError(f"unknown prior {self.prior!r}; known: {PRIORS}")
        if self.inputs not in INPUTS:
            raise ValueError(f"unknown inputs {self.inputs!r}; known: {INPUTS}")
        if self.heading not in HEADINGS:
            raise ValueError(f"unknown heading {self.heading!r}; known: {HEADINGS}")
        if self.heading in ("gyro", "auto") and self.prior != "gyro_wheel":
            raise ValueError(
                f"heading {self.heading!r} needs the gyro_wheel prior (prior {self.prior!r} has no gyro heading)"
            )
        sizes = {"T": self.T, "C": self.C, "F": self.F, "R": self.R, "K": self.K, "hidden": self.hidden}
        bad = [k for k, v in sizes.items() if not 1 <= v <= 4096] + [k for k in ("N", "layers") if getattr(self, k) < 0]
        if bad:
            raise ValueError(f"sizes out of range: {', '.join(f'{k}={getattr(self, k)}' for k in bad)}")
        return self


def compatible(cfg: ModelConfig, expected: ModelConfig) -> bool:
    """Whether a snapshot's architecture serves a consumer that expects `expected`: the same, or a
    heading chosen by an "auto" learner (gyro or learned) where "auto" is expected."""
    if cfg == expected:
        return True
    return expected.heading == "auto" and cfg.heading in HEADINGS and replace(cfg, heading="auto") == expected


def correction_mask(cfg: ModelConfig) -> tuple[float, float, float]:
    """Which components of (dx, dy, dθ) the network corrects: with heading "gyro" not dθ. The training
    loss leaves the others out, so their output row keeps its zero initialisation (build_model) and every
    backend predicts a zero correction there without a mask of its own."""
    return (1.0, 1.0, 0.0 if cfg.heading == "gyro" else 1.0)


def reduced_length(cfg: ModelConfig) -> int:
    """T after the N stride-2 reductions ("same"-style padding): 10 → 5 → 3 for the paper's model."""
    t = cfg.T
    for _ in range(cfg.N):
        t = (t - 1) // 2 + 1
    return t


def tensor_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Every parameter's name and shape, in the order of the torch model's state_dict()."""
    F, K, C = cfg.F, cfg.K, cfg.C
    if cfg.arch == "remnet2d":
        se = max(1, F // cfg.R)
        out: dict[str, tuple[int, ...]] = {"stem.weight": (F, 1, K, 1), "stem.bias": (F,)}
        for i in range(cfg.N):
            res, red = f"rrms.{i}.0", f"rrms.{i}.1"
            out |= {
                f"{res}.conv.weight": (F, F, K, 1),
                f"{res}.conv.bias": (F,),
                f"{res}.se.fc1.weight": (se, F),
                f"{res}.se.fc1.bias": (se,),
                f"{res}.se.fc2.weight": (F, se),
                f"{res}.se.fc2.bias": (F,),
                f"{red}.wide.weight": (F, F, K, 1),
                f"{red}.wide.bias": (F,),
                f"{red}.narrow.weight": (F, F, 1, 1),
                f"{red}.narrow.bias": (F,),
            }
        return out | {"head.weight": (3, reduced_length(cfg) * C * F), "head.bias": (3,)}
    if cfg.arch == "ffnn":
        out, width = {}, cfg.T * C
        for i in range(cfg.layers):  # net.{2i} = Linear, net.{2i+1} = ReLU; then Dropout, Linear
            out |= {f"net.{2 * i}.weight": (cfg.hidden, width), f"net.{2 * i}.bias": (cfg.hidden,)}
            width = cfg.hidden
        last = 2 * cfg.layers + 1
        return out | {f"net.{last}.weight": (3, width), f"net.{last}.bias": (3,)}
    raise ValueError(f"unknown architecture {cfg.arch!r}; known: {sorted(ARCHS)}")
