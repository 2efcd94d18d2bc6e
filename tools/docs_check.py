"""The docs' worked examples, run as written: every command block of README.md and docs/*.md marked
runnable is run in a temporary folder (one per document, blocks in order), a command that fails
fails the check, and the output shown is regenerated from the run where the block asks for it.

A block is marked by an HTML comment on the line before its fence (invisible on GitHub, plain in
the source):

    <!-- docs-check: run -->             run it; every command must exit 0
    <!-- docs-check: run output -->      ... and rewrite the output shown under each `$ ` command
    <!-- docs-check: run slow -->        only with --all (make docs-check), not in `make test`
    <!-- docs-check: run exit=2 -->      every command must exit 2 (the documented errors)

A ```sh block is one bash script (set -euo pipefail). In a ```console block each line starting
with `$ ` is a command (a trailing backslash continues it) and the lines up to the next one are its
output: stdout and stderr as a terminal shows them, log timestamps cut, the temporary folder
written as `.`. A command that needs the products of a slow block must be in a slow block itself.

    python tools/docs_check.py              # the fast blocks of every document (what make test runs)
    python tools/docs_check.py --all        # every block, the 4-minute ones too (make docs-check)
    python tools/docs_check.py --all --write docs/bags.md   # and write the regenerated outputs back
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ("README.md", "docs/*.md")
MARK = re.compile(r"^<!--\s*docs-check:(.*?)-->\s*$")
FENCE = re.compile(r"^(`{3,})\s*([\w-]*)")
OPTIONS = {"run", "output", "slow"}
LANGS = {"sh", "console"}
_STAMP = re.compile(r"^\d{4}-\d\d-\d\d[ T]\d\d:\d\d:\d\d[,.]\d+\s+", re.M)
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
TIMEOUT_S = 900.0


class DocsError(Exception):
    """A marked block that cannot be run as marked (an unknown option, a language that is no shell)."""


@dataclass
class Block:
    path: Path
    line: int  # 1-based line of the fence
    lang: str
    body: list[str]  # the lines between the fences
    slow: bool = False
    output: bool = False
    exit: int = 0

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path}:{self.line}"


@dataclass
class Command:
    text: str  # as bash runs it (continuations joined)
    first: int  # index in Block.body of its `$ ` line
    out: tuple[int, int]  # body[out[0]:out[1]]: the output shown under it


@dataclass
class Result:
    block: Block
    command: str
    code: int
    output: str
    seconds: float
    ok: bool = field(init=False)

    def __post_init__(self) -> None:
        self.ok = self.code == self.block.exit


def parse_options(text: str, where: str) -> dict[str, object]:
    opts: dict[str, object] = {"slow": False, "output": False, "exit": 0}
    words = text.split()
    if "run" not in words:
        raise DocsError(f"{where}: a docs-check mark says what to do, starting with 'run': {text.strip()!r}")
    for w in words:
        key, _, value = w.partition("=")
        if key == "exit" and value.isdigit():
            opts["exit"] = int(value)
        elif key in OPTIONS and not value:
            if key != "run":
                opts[key] = True
        else:
            raise DocsError(f"{where}: unknown docs-check option {w!r} (run, output, slow, exit=N)")
    return opts


def blocks(path: Path, text: str | None = None) -> list[Block]:
    """The marked fenced blocks of one Markdown file, in order."""
    lines = (path.read_text() if text is None else text).splitlines()
    out: list[Block] = []
    i = 0
    while i < len(lines):
        m = MARK.match(lines[i])
        if not m:
            i += 1
            continue
        where = f"{path}:{i + 1}"
        f = FENCE.match(lines[i + 1]) if i + 1 < len(lines) else None
        if f is None:
            raise DocsError(f"{where}: a docs-check mark must be right above a ``` fence")
        fence, lang = f.group(1), f.group(2)
        if lang not in LANGS:
            raise DocsError(f"{where}: only ```sh and ```console blocks run, not {lang or 'a plain block'!r}")
        end = next((j for j in range(i + 2, len(lines)) if lines[j].startswith(fence)), None)
        if end is None:
            raise DocsError(f"{where}: the block is never closed")
        opts = parse_options(m.group(1), where)
        out.append(Block(path, i + 2, lang, lines[i + 2 : end], **opts))  # type: ignore[arg-type]
        i = end + 1
    return out


def commands(block: Block) -> list[Command]:
    """A console block's `$ ` commands with the lines of output shown under each."""
    cmds: list[Command] = []
    i = 0
    body = block.body
    while i < len(body):
        if not body[i].startswith("$ "):
            if not cmds:
                raise DocsError(f"{block.where}: a console block starts with a `$ ` command")
            i += 1
            continue
        first, parts = i, [body[i][2:]]
        while parts[-1].endswith("\\") and i + 1 < len(body):
            i += 1
            parts.append(body[i])
        text = "\n".join(parts)
        i += 1
        end = next((j for j in range(i, len(body)) if body[j].startswith("$ ")), len(body))
        cmds.append(Command(text, first, (i, end)))
        i = end
    return cmds


def normalize(raw: str, workdir: Path) -> list[str]:
    """What a reader sees of a command's output: a progress bar's last state, no colour codes, no log
    timestamps, the temporary folder as `.`, the checkout's paths relative to it, no trailing blanks."""
    lines = []
    for line in _ANSI.sub("", raw).split("\n"):  # not splitlines(): it splits at \r too
        line = line.rsplit("\r", 1)[-1].rstrip()
        line = _STAMP.sub("", line)
        for d in {str(workdir.resolve()), str(workdir)}:
            line = line.replace(d + "/", "").replace(d, ".")
        line = line.replace(str(ROOT) + "/", "")  # the checkout's files (deploy/robots/...) as a reader's
        lines.append(line)
    while lines and not lines[-1]:
        lines.pop()
    return lines


def environment() -> dict[str, str]:
    """The commands find this interpreter's odomlearn, evo and pytest first; Python output unbuffered,
    so stdout and stderr interleave as in a terminal."""
    bin_dir = os.path.dirname(sys.executable)
    return dict(os.environ, PATH=bin_dir + os.pathsep + os.environ.get("PATH", ""), PYTHONUNBUFFERED="1")


def run_script(script: str, workdir: Path, timeout: float = TIMEOUT_S) -> tuple[int, str, float]:
    t0 = time.monotonic()
    try:
        p = subprocess.run(
            ["bash", "-c", "set -euo pipefail\n" + script],
            cwd=workdir,
            env=environment(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            timeout=timeout,
        )  # bytes: text mode would turn a progress bar's \r into new lines
        code, out = p.returncode, p.stdout.decode(errors="replace")
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode(errors="replace") if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        code, out = 124, out + f"\n(timed out after {timeout:.0f} s)"
    return code, out, time.monotonic() - t0


def run_block(block: Block, workdir: Path) -> tuple[list[Result], list[str] | None]:
    """Runs one block; returns its results and, for an `output` block, its body with the outputs
    regenerated (None otherwise). Stops at the first command that does not exit as marked."""
    if block.lang == "sh":
        code, out, dt = run_script("\n".join(block.body), workdir)
        return [Result(block, "\n".join(block.body), code, out, dt)], None
    results: list[Result] = []
    body = list(block.body)
    shift = 0
    for cmd in commands(block):
        code, out, dt = run_script(cmd.text, workdir)
        results.append(Result(block, cmd.text, code, out, dt))
        if block.output:
            a, b = cmd.out[0] + shift, cmd.out[1] + shift
            new = normalize(out, workdir)
            body[a:b] = new
            shift += len(new) - (b - a)
        if not results[-1].ok:
            break
    return results, body if block.output else None


def check_document(path: Path, workdir: Path, slow: bool = False, write: bool = False) -> list[Result]:
    """Runs the document's marked blocks in order in workdir (the fast ones, or all with slow); with
    write, puts the regenerated outputs into the file. Stops at the first failure."""
    text = path.read_text()
    lines = text.splitlines()
    results: list[Result] = []
    replaced: list[tuple[Block, list[str]]] = []
    for block in blocks(path, text):
        if block.slow and not slow:
            continue
        res, body = run_block(block, workdir)
        results += res
        if body is not None and all(r.ok for r in res):
            replaced.append((block, body))
        if not all(r.ok for r in res):
            break
    if write and replaced:
        for block, body in sorted(replaced, key=lambda rb: -rb[0].line):  # bottom up: line numbers hold
            lines[block.line : block.line + len(block.body)] = body
        path.write_text("\n".join(lines) + ("\n" if text.endswith("\n") else ""))
    return results


def documents(names: list[str] | None = None) -> list[Path]:
    if names:
        return [Path(n).resolve() for n in names]
    return sorted({p for pattern in DOCS for p in ROOT.glob(pattern)})


def report(results: list[Result]) -> str:
    lines = []
    for r in results:
        head = r.command.splitlines()[0] + (" …" if "\n" in r.command else "")
        status = "ok" if r.ok else f"FAILED (exit {r.code}, expected {r.block.exit})"
        lines.append(f"{r.block.where}: {status} in {r.seconds:.1f} s: {head}")
        if not r.ok:
            lines += ["    " + ln for ln in r.output.rstrip().splitlines()[-30:]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tools/docs_check.py", description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="*", help="Markdown files (default: README.md and docs/*.md)")
    p.add_argument("--all", action="store_true", help="also the slow blocks (make docs-check)")
    p.add_argument("--write", action="store_true", help="write the regenerated outputs back into the files")
    p.add_argument("--keep", action="store_true", help="keep the temporary folders (their paths are printed)")
    args = p.parse_args(argv)
    failed = False
    for path in documents(args.files):
        try:
            marked = [b for b in blocks(path) if args.all or not b.slow]
        except DocsError as exc:
            print(f"docs_check: error: {exc}", file=sys.stderr)
            return 2
        if not marked:
            continue
        workdir = Path(tempfile.mkdtemp(prefix=f"docs-{path.stem}-"))
        results = check_document(path, workdir, slow=args.all, write=args.write)
        print(report(results), flush=True)
        failed |= not results or not all(r.ok for r in results)
        if args.keep:
            print(f"{path.name}: ran in {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
