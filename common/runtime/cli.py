"""The argparse parent every command shares, so `odomlearn X --help` and `python -m services.X --help` agree."""

from __future__ import annotations

import argparse

from odomlearn.common.runtime import zconf


def parser(prog: str, description: str, default_mode: str = "client") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    zconf.add_common_args(p, default_mode=default_mode)
    return p
