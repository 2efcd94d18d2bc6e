"""docs/parameters.md: every command's parameters with their defaults, generated from the parsers the
commands themselves use, so the page cannot drift from `--help` (tests/test_docs.py checks it is current).

    python -m odomlearn.tools.parameters           # print the page
    python -m odomlearn.tools.parameters --write   # write docs/parameters.md
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from odomlearn.tools.cli import COMMANDS

PAGE = Path(__file__).resolve().parent.parent / "docs" / "parameters.md"
# Defaults read from the environment at parser-build time: the page shows them with these unset.
_ENV_PREFIXES = ("ODOMLEARN_", "ROS_", "ZENOH_", "RMW_")
# Defaults that depend on the day or the machine, shown as words.
_VARIABLE = {("up", "--run-dir"), ("demo", "--run-dir")}

HEADER = """# Parameters

Every command's flags with their defaults, generated from the parsers the commands use
(`python -m odomlearn.tools.parameters --write`; `tests/test_docs.py` fails when this page is not
current). A default read from an environment variable is shown as it is with that variable unset;
the help text names the variable. `odomlearn <command> --help` prints the same.
"""


@contextlib.contextmanager
def _clean_environment() -> Iterator[None]:
    saved = {k: v for k, v in os.environ.items() if k.startswith(_ENV_PREFIXES)}
    for k in saved:
        del os.environ[k]
    try:
        yield
    finally:
        os.environ.update(saved)


def parser_of(command: str) -> argparse.ArgumentParser:
    module = importlib.import_module(COMMANDS[command][0])
    build = module.build_parser
    return build(command) if command in ("up", "demo") else build()


def _default(command: str, a: argparse.Action) -> str:
    if (command, a.option_strings[0] if a.option_strings else a.dest) in _VARIABLE:
        return "(per run)"
    if isinstance(a, argparse._StoreTrueAction | argparse._StoreFalseAction | argparse.BooleanOptionalAction):
        return "on" if a.default else "off"
    if a.default is None or a.default == argparse.SUPPRESS:
        return ""
    if isinstance(a.default, list | tuple):
        return ", ".join(str(v) for v in a.default) if a.default else ""
    return str(a.default)


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def section(command: str) -> list[str]:
    p = parser_of(command)
    lines = [f"## `odomlearn {command}`", "", _cell(COMMANDS[command][1]) + ".", ""]
    lines += ["| parameter | default | meaning |", "|---|---|---|"]
    for a in p._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        name = ", ".join(f"`{o}`" for o in a.option_strings) if a.option_strings else f"`{a.metavar or a.dest}`"
        if a.choices and not isinstance(a.choices, dict):
            name += " {" + ", ".join(map(str, a.choices)) + "}"
        default = _default(command, a)
        lines.append(f"| {name} | {_cell(f'`{default}`') if default else ''} | {_cell(a.help or '')} |")
    return lines + [""]


def page() -> str:
    with _clean_environment():
        body = [HEADER]
        for command in COMMANDS:
            body += section(command)
    return "\n".join(body).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m odomlearn.tools.parameters", description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help=f"write {PAGE.relative_to(PAGE.parent.parent)}")
    args = ap.parse_args(argv)
    text = page()
    if args.write:
        PAGE.write_text(text)
        print(f"wrote {PAGE}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
