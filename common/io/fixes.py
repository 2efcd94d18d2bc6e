"""The fix a consistency finding prints, as keys a user (or `odomlearn calibrate`) applies.

A fix is a mapping of dotted keys to values: ``imu.*``, ``wheels.*``, ``labels.*`` and ``fusion.*``
are topic-map keys (docs/bags.md), ``robot.*`` keys of the robot description
(common/odometry/robot.py, passed with --robot-description). It is printed at the end of the
finding's line as ``fix: key: value, key: value`` in YAML flow style, so the line itself is the
recipe: parse() reads it back and apply() writes it into the map and the description.
"""

from __future__ import annotations

import copy
from typing import Any

import yaml

MAP_SECTIONS = ("imu", "wheels", "labels", "fusion")
ROBOT = "robot"


def flow(value: Any) -> str:
    """One value in YAML flow style (numbers rounded to 6 significant digits)."""
    return (
        yaml.safe_dump(_round(value), default_flow_style=True, sort_keys=False, width=10_000)
        .strip()
        .removesuffix("...")
        .strip()
    )


def _round(value: Any) -> Any:
    if isinstance(value, float):
        return float(f"{value:.6g}") + 0.0
    if isinstance(value, dict):
        return {k: _round(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_round(v) for v in value]
    return value


def render(fix: dict[str, Any]) -> str:
    """'key: value, key: value' (what follows 'fix: ' in a finding's line)."""
    return ", ".join(f"{k}: {flow(v)}" for k, v in fix.items())


def is_key(key: str) -> bool:
    section, _, name = key.partition(".")
    return bool(name) and (section in MAP_SECTIONS or section == ROBOT)


def parse(line: str) -> dict[str, Any] | None:
    """The fix printed in a line (a refusal, a CHECK warning), or None when it has none that can be
    applied (a fix in words). Explanations after the fix are in parentheses and ignored."""
    if "fix: " not in line:
        return None
    text = line.rsplit("fix: ", 1)[1].split(" (", 1)[0].strip().rstrip(";.")
    try:
        data = yaml.safe_load("{" + text + "}")
    except yaml.YAMLError:
        return None
    if not isinstance(data, dict) or not data or not all(isinstance(k, str) and is_key(k) for k in data):
        return None
    return data


def apply(topic_map: dict, robot: dict | None, fix: dict[str, Any]) -> tuple[dict, dict | None]:
    """Copies of the topic map and robot description (plain data) with the fix written into them."""
    tm, rd = copy.deepcopy(topic_map), copy.deepcopy(robot) if robot is not None else None
    for key, value in fix.items():
        section, _, name = key.partition(".")
        if section == ROBOT:
            if rd is None:
                raise ValueError(f"{key}: a robot-description key, but no robot description to apply it to")
            rd[name] = value
        else:
            tm.setdefault(section, {})
            tm[section] = dict(tm[section], **{name: value})
    return tm, rd
