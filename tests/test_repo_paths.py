"""Every path of this repository that its comments, docstrings and documents name exists.

What counts as a path of this repository (anything else is someone else's and is left alone):

- a token starting with one of the repository's top-level folders (`common/`, `tools/`, `.ci/`, …),
  not preceded by another path component, or a top-level file (`README.md`, `Makefile`, …);
  a `:line` after it must be a line of the file, each `::name` a definition in it (pytest's ids),
  and a `#anchor` after a Markdown file one of its headings;
- `module.name` after a Python path (`common/wire/keys.ODOM_NAMES`) or a dotted import name
  (`odomlearn.common.wire.messages.FusedSample`, `odomlearn.tools.cli:main`): the module is a file or
  package of the repository and each name after it is defined there;
- a Markdown link's relative target (`[fused](fused.md#covariance-calibration)`), from the linking file;
- a glob (`docs/*.md`): it matches a file.

Skipped: placeholders (`deploy/robots/<name>.yaml`, `services/{x}/`, `NAME`) and another project's
files named as such ("rmw_zenoh's docs/design.md"). A file is "of the repository"
when git tracks it or would (untracked but not ignored), so a generated file that is ignored does not
count. Generated data (docs/results' JSON and CSV) is not scanned; the generated reports are, since their
text comes from tools/evaluation/report.py.
"""

from __future__ import annotations

import fnmatch
import re
import subprocess
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Fixed, not read from git: a folder that disappears must make its stale mentions fail, not unchecked.
TOP_DIRS = (".ci", "benchmarks", "common", "deploy", "docs", "requirements", "services", "tests", "tools")
TOP_FILES = ("MANIFEST.in", "Makefile", "README.md", "pyproject.toml", "setup.py")
PACKAGES = ("common", "deploy", "services", "tools")  # odomlearn.<package> is the repository's <package>/
SCANNED_SUFFIXES = {".py", ".md", ".yaml", ".toml", ".conf", ".json5", ".txt", ".in", ".example"}
SCANNED_NAMES = {"Makefile", ".ci/run"}
NOT_SCANNED = re.compile(r"^docs/results/.*\.(json|csv)$")  # generated figures

# Paths that are named on purpose although no checkout has them, each with the reason. Empty today:
# the files the product writes at runtime are named with a placeholder (deploy/robots/<name>.ekf.json).
ALLOWED: dict[str, str] = {}

PLACEHOLDER_CHARS = set("<>{}[]…$%|\\^")  # and a regular expression's
GLOB_CHARS = set("*?")
PLACEHOLDER_WORDS = {"NAME", "DIR", "FILE", "PATH", "ROBOT", "X", "N"}

_TOP = "|".join(re.escape(d) for d in TOP_DIRS)
_FILES = "|".join(re.escape(f) for f in TOP_FILES)
# Not after a word, a dot, a slash, `~`, `$`, `@` or `-`: `/work/x/common/...`, `~/tools/...`,
# `odomlearn/tools/...` (a wheel's) and `$DIR/docs/...` are other trees.
_LEAD = r"(?<![\w./~$@-])"
PATH_TOKEN = re.compile(rf"{_LEAD}(?:(?:{_TOP})/[^\s`'\"()\[\],;]*|(?:{_FILES})(?![\w.-])[^\s`'\"()\[\],;]*)")
DOTTED = re.compile(r"(?<![\w.])odomlearn\.((?:" + "|".join(PACKAGES) + r")(?:\.\w+)*)(?::(\w+))?")
MD_LINK = re.compile(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
POSSESSIVE = re.compile(r"\w's\s+$")  # "rmw_zenoh's docs/design.md": that project's file
FENCE = re.compile(r"^\s*(`{3,}|~{3,})")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


@dataclass(frozen=True)
class Tree:
    """The repository's files (as git tracks them, or would) and its folders."""

    files: frozenset[str]
    dirs: frozenset[str]
    suffixes: frozenset[str]  # the files' extensions (`.py`, `.md`, …)

    @classmethod
    def of(cls, names: list[str]) -> Tree:
        files = frozenset(n for n in names if (ROOT / n).is_file())
        dirs = {p.as_posix() for n in files for p in Path(n).parents if p.as_posix() != "."}
        return cls(files, frozenset(dirs), frozenset(Path(n).suffix for n in files))

    def exists(self, path: str) -> bool:
        path = path.rstrip("/")
        return path in self.files or path in self.dirs

    def module(self, dotted: list[str]) -> str | None:
        """The file of a module given as path parts (a package is its __init__.py), or None."""
        base = "/".join(dotted)
        for candidate in (f"{base}.py", f"{base}/__init__.py"):
            if candidate in self.files:
                return candidate
        return base if base in self.dirs else None  # a namespace folder (tests/, benchmarks/)


@cache
def _text(path: str) -> str:
    return (ROOT / path).read_text(encoding="utf-8")


def defines(path: str, name: str) -> bool:
    """Whether the Python file defines `name` anywhere (a def, class, assignment, field, attribute or import):
    enough to catch a renamed or removed one, without importing the module."""
    if name.startswith("__") or not path.endswith(".py"):
        return True
    n = re.escape(name)
    forms = (
        rf"^[ \t]*(?:async[ \t]+)?def[ \t]+{n}\b",
        rf"^[ \t]*class[ \t]+{n}\b",
        rf"^[ \t]*(?:self\.)?{n}[ \t]*(?::[^\n=]*)?=(?!=)",  # an assignment, annotated or not
        rf"^[ \t]*{n}[ \t]*:[ \t]*\S",  # a dataclass or NamedTuple field
        rf"^[ \t]*(?:from[ \t]+\S+[ \t]+)?import[ \t]+(?:\([^)]*|[^\n]*)\b{n}\b",  # a re-export
    )
    return any(re.search(form, _text(path), re.M) for form in forms)


def slug(heading: str) -> str:
    """A heading's anchor as GitHub makes it: link text kept, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


@cache
def anchors(path: str) -> frozenset[str]:
    seen: dict[str, int] = {}
    out = set()
    fenced = False
    for line in _text(path).splitlines():
        if FENCE.match(line):
            fenced = not fenced
        m = None if fenced else HEADING.match(line)
        if m:
            s = slug(m.group(2))
            out.add(f"{s}-{seen[s]}" if s in seen else s)  # GitHub numbers repeated headings
            seen[s] = seen.get(s, 0) + 1
    return frozenset(out)


def _glob_matches(tree: Tree, pattern: str) -> bool:
    return any(fnmatch.fnmatchcase(p, pattern) for p in tree.files | tree.dirs)


def _placeholder(path: str) -> bool:
    if PLACEHOLDER_CHARS & set(path) or "..." in path:
        return True
    return any(part.split(".")[0] in PLACEHOLDER_WORDS for part in path.split("/"))


def check_suffix(tree: Tree, path: str, suffix: str) -> str | None:
    """What is wrong with `:line`, `::name` or `#anchor` after an existing path, or None."""
    if not suffix or path not in tree.files:
        return None
    if suffix.startswith("#"):
        anchor = suffix[1:]
        if path.endswith(".md") and anchor and anchor not in anchors(path):
            return f"no heading #{anchor} in {path}"
        return None
    if suffix.startswith("::"):
        for name in suffix[2:].split("::"):
            name = name.split("[")[0]  # a parametrised id
            if name and not defines(path, name):
                return f"{name} is not defined in {path}"
        return None
    m = re.fullmatch(r":(\d+)(?:-(\d+))?", suffix)
    if m:
        last = int(m.group(2) or m.group(1))
        lines = len(_text(path).splitlines())
        return None if last <= lines else f"{path} has {lines} lines, not {last}"
    return None


def check_module(tree: Tree, parts: list[str], where: str) -> str | None:
    """`parts` = a module's path parts and names defined in it (`common wire keys ODOM_NAMES`): the longest
    prefix that is a module of the repository must leave only names it defines (a name's own attributes,
    Class.method, are looked for in the same file)."""
    for k in range(len(parts), 0, -1):
        module = tree.module(parts[:k])
        if module is not None:
            missing = [n for n in parts[k:] if not defines(module, n)]
            return f"{missing[0]} is not defined in {module}" if missing else None
    return f"no such module ({where})"


def check_path_token(tree: Tree, token: str) -> str | None:
    """What is wrong with a path token, or None when it is fine or no path of this repository."""
    token = token.rstrip(".,:;!?")
    m = re.match(r"([^:#]*)(.*)", token)
    assert m
    path, suffix = m.group(1), m.group(2)
    path = path.rstrip(".")
    if not path or _placeholder(path) or path in ALLOWED:
        return None
    if GLOB_CHARS & set(path):  # `docs/*.md`: a pattern of the repository's files matches one at least
        return None if _glob_matches(tree, path) else "no file matches"
    if tree.exists(path):
        return check_suffix(tree, path, suffix)
    # `dir/module.name.attr`: a Python module of the repository and names defined in it
    head, _, tail = path.rpartition("/")
    if "." in tail:
        stem, *names = tail.split(".")
        file = tree.module([*head.split("/"), stem])
        if file is not None and not (len(names) == 1 and f".{names[0]}" in tree.suffixes):  # not a file's name
            missing = [n for n in names if not defines(file, n)]
            return f"{missing[0]} is not defined in {file}" if missing else None
    elif tree.module(path.split("/")) is not None:  # `common/wire/codec`: the module
        return None
    return "no such path"


def check_markdown_link(tree: Tree, source: str, target: str) -> str | None:
    if re.match(r"^[a-z][\w+.-]*:|^//", target, re.I):  # a URL, mailto:
        return None
    path, _, anchor = target.partition("#")
    if not path:
        resolved = source
    else:
        full = (ROOT / source).parent / path
        try:
            resolved = full.resolve().relative_to(ROOT).as_posix()
        except ValueError:
            return "points outside the repository"
        if resolved in ALLOWED:
            return None
        if not tree.exists(resolved):
            return f"no such path ({resolved})"
    return check_suffix(tree, resolved, f"#{anchor}") if anchor else None


def problems(tree: Tree, source: str, text: str) -> list[str]:
    """One line per bad mention in `text` (the file `source`): `source:line: mention: what is wrong`."""
    out = []
    markdown = source.endswith(".md")
    for number, line in enumerate(text.splitlines(), 1):
        found: list[tuple[str, str | None]] = []
        for m in PATH_TOKEN.finditer(line):
            if not POSSESSIVE.search(line[: m.start()]):
                found.append((m.group(0), check_path_token(tree, m.group(0))))
        for m in DOTTED.finditer(line):
            parts = m.group(1).split(".")
            if m.group(2):
                parts.append(m.group(2))
            name = m.group(0).rstrip(".")
            found.append((name, None if parts[-1] in PLACEHOLDER_WORDS else check_module(tree, parts, name)))
        if markdown:
            for m in MD_LINK.finditer(line):
                found.append((f"({m.group(1)})", check_markdown_link(tree, source, m.group(1))))
        out += [f"{source}:{number}: {mention}: {why}" for mention, why in found if why]
    return out


@cache
def repository() -> tuple[Tree, tuple[str, ...]]:
    """The tree and the files to scan (git's tracked files and the untracked ones it does not ignore)."""
    cmd = ["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others", "--exclude-standard"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except FileNotFoundError:
        pytest.skip("git is not installed")
    if r.returncode != 0:
        pytest.skip(f"not a git checkout: {r.stderr.strip()}")
    tree = Tree.of(sorted(set(r.stdout.split("\0")) - {""}))
    scanned = tuple(
        f
        for f in sorted(tree.files)
        if (Path(f).suffix in SCANNED_SUFFIXES or f in SCANNED_NAMES) and not NOT_SCANNED.match(f)
    )
    return tree, scanned


def test_the_top_level_folders_are_the_ones_listed():
    tree, _ = repository()
    top = {d for d in tree.dirs if "/" not in d}
    assert top == set(TOP_DIRS), f"update TOP_DIRS in {Path(__file__).name}: the repository has {sorted(top)}"
    assert {f for f in TOP_FILES if f not in tree.files} == set()


def test_every_path_named_in_the_repository_exists():
    tree, scanned = repository()
    assert len(scanned) > 100 and "README.md" in scanned and "tools/evaluation/report.py" in scanned
    found = [p for source in scanned for p in problems(tree, source, _text(source))]
    assert not found, "paths named but not in the repository (fix the mention):\n" + "\n".join(found)


def test_the_allowed_paths_are_still_named_and_still_missing():
    tree, scanned = repository()
    for path in ALLOWED:
        assert not tree.exists(path), f"{path} exists now: remove it from ALLOWED"
        assert any(path in _text(f) for f in scanned), f"{path} is named nowhere: remove it from ALLOWED"


def test_the_checker_flags_stale_mentions_and_accepts_the_forms_in_use():
    tree, _ = repository()
    good = (
        "`common/wire/messages.py`, common/wire/keys.ODOM_NAMES, common/wire/codec, (docs/fused.md), .ci/run"
        " odomlearn.common.wire.messages.FusedSample odomlearn.tools.cli:main tests/test_repo_paths.py:5"
        " tests/test_repo_paths.py::test_the_top_level_folders_are_the_ones_listed deploy/robots/<name>.yaml"
        " docs/*.md rmw_zenoh's docs/design.md /work/x/common/nope.py ~/tools/nope odomlearn.services.X"
        " [fused](fused.md#covariance-calibration) [gyro](#gyro-bias-commonodometrygyro_biaspy)"
    )
    assert problems(tree, "docs/model.md", good) == []
    # written in pieces, so that the scan of this file does not take them for mentions
    here = "tests/" + "test_repo_paths.py"
    missing = "/".join(("deploy", "no_such.yaml"))
    stale = {
        "/".join(("common", "messages.py")): "no such path",
        "/".join(("common", "wire", "keys.NO_SUCH_KEY")): "NO_SUCH_KEY is not defined in common/wire/keys.py",
        "tools/" + "cli.md": "no such path",  # beside tools/cli.py
        "docs/" + "*.rst": "no file matches",
        "README.md" + "#no-such-heading": "no heading #no-such-heading in README.md",
        f"{here}:99999": f"{here} has {len(_text(here).splitlines())} lines, not 99999",
        f"{here}::test_nothing": f"test_nothing is not defined in {here}",
        f"[x](../{missing})": f"no such path ({missing})",
        "[y](fused.md#" + "no-such)": "no heading #no-such in docs/fused.md",
        "odomlearn." + "common.wire.no_such": "no_such is not defined in common/wire/__init__.py",
    }
    found = problems(tree, "docs/model.md", " ".join(stale))
    assert sorted(p.split(": ", 2)[2] for p in found) == sorted(stale.values()), found
    assert all(p.startswith("docs/model.md:1: ") for p in found)
