"""Faults put into the labels of any fused stream (simulated, bag, MCAP, live), for testing what the
system does when its reference fails: dark rooms, and the ways a tracking camera lies.

    outage   no label from START for DURATION seconds (a dark room)
    scale=F  the label's motion from START is scaled by F for DURATION s (a VIO drifting in scale, or a
             forger's plausible-but-wrong labels); afterwards it moves normally again, offset
    freeze   the label repeats its pose at START for DURATION s while valid (a known tracking-camera
             failure); afterwards it moves normally again, from where it froze
    jump=D   at START the label jumps D metres along the odom frame's x and stays there (a
             relocalisation); DURATION is ignored

Times are seconds of data from the stream's first row. LabelFaults applies a list of them to
(seq, row) items one at a time; the labels keep their validity unless an outage removes them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from odomlearn.common.io.fusion import Row
from odomlearn.common.odometry.se2 import compose_scalar, relative_scalar

__all__ = ["LabelFault", "LabelFaults", "KINDS", "parse_fault"]

KINDS = ("outage", "scale", "freeze", "jump")
Pose = tuple[float, float, float]
_IDENTITY: Pose = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class LabelFault:
    start: float  # [s] of data from the first row
    duration: float  # [s]
    kind: str = "outage"
    value: float = 0.0  # scale factor (scale), metres (jump)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown label fault {self.kind!r}; known: {', '.join(KINDS)}")
        if not (math.isfinite(self.start) and self.start >= 0 and math.isfinite(self.duration)):
            raise ValueError("a label fault needs a start ≥ 0 and a finite duration")
        if self.kind != "jump" and not self.duration > 0:
            raise ValueError(f"a {self.kind} needs a duration > 0")
        if self.kind == "scale" and not (math.isfinite(self.value) and self.value > 0):
            raise ValueError("scale=F needs a factor F > 0")
        if self.kind == "jump" and not math.isfinite(self.value):
            raise ValueError("jump=D needs a finite distance D [m]")

    @property
    def end(self) -> float:
        return self.start + self.duration


def parse_fault(text: str) -> LabelFault:
    """ "START:DURATION[:KIND[=VALUE]]" → LabelFault (ValueError with a one-line reason)."""
    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"{text!r}: expected START:DURATION[:KIND[=VALUE]], e.g. 600:40:scale=1.6")
    try:
        start, duration = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"{text!r}: START and DURATION are seconds") from None
    kind, value = "outage", 0.0
    if len(parts) == 3:
        kind, _, v = parts[2].partition("=")
        if kind in ("scale", "jump"):
            try:
                value = float(v)
            except ValueError:
                example = "1.6" if kind == "scale" else "0.3"
                raise ValueError(f"{text!r}: {kind} needs a value, e.g. {kind}={example}") from None
    return LabelFault(start, duration, kind, value)


class LabelFaults:
    """Applies faults to labels row by row (module docstring)."""

    def __init__(self, faults: Iterable[LabelFault]) -> None:
        self.faults = sorted(faults, key=lambda f: f.start)
        self.t0: float | None = None
        self.offset: Pose = _IDENTITY  # faulty = offset ∘ true, outside a running fault
        self.active: LabelFault | None = None
        self._anchor: tuple[Pose, Pose] | None = None  # (true, faulty) label at the active fault's start
        self._last: tuple[Pose, Pose] | None = None  # (true, faulty) of the last label seen
        self._next = 0
        self.applied = {k: 0 for k in KINDS}  # labels changed (or removed) per kind

    def label(self, t: float, label: Pose | None) -> Pose | None:
        """The faulty label of a row at data time t [s] (None: no label)."""
        if self.t0 is None:
            self.t0 = t
        dt = t - self.t0
        if self.active is not None and dt >= self.active.end:
            self._end()
        while self._next < len(self.faults) and dt >= self.faults[self._next].start:
            f = self.faults[self._next]
            self._next += 1
            if f.kind == "jump":
                self.offset = compose_scalar((f.value, 0.0, 0.0), self.offset)
                self.applied["jump"] += 1
            elif dt < f.end:
                if self.active is not None:
                    self._end()
                self.active, self._anchor = f, None
        if label is None:
            return None
        act = self.active
        if act is not None and act.kind == "outage":
            self.applied["outage"] += 1
            return None
        if act is None:
            out = compose_scalar(self.offset, label)
        else:
            if self._anchor is None:
                self._anchor = (label, compose_scalar(self.offset, label))
            true0, faulty0 = self._anchor
            if act.kind == "freeze":
                out = faulty0
            else:
                rel = relative_scalar(true0, label)
                out = compose_scalar(faulty0, (rel[0] * act.value, rel[1] * act.value, rel[2]))
            self.applied[act.kind] += 1
        self._last = (label, out)
        return out

    def _end(self) -> None:
        """A scale or freeze ends: the label moves normally again from where the fault left it."""
        if self._last is not None and self.active is not None and self.active.kind != "outage":
            true, faulty = self._last
            self.offset = compose_scalar(faulty, relative_scalar(true, _IDENTITY))  # faulty ∘ true⁻¹
        self.active, self._anchor = None, None

    def rows(self, items: Iterable[tuple[int, Row]]) -> Iterator[tuple[int, Row]]:
        for seq, (t, u, label) in items:
            yield seq, (t, u, self.label(t, label))
