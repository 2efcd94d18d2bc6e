"""The docs' worked examples run as written (tools/docs_check.py): the fast marked blocks of README.md
and docs/*.md, each document in an empty folder, every command exiting as marked. `make docs-check`
runs the slow ones too and writes the regenerated outputs back."""

from __future__ import annotations

from pathlib import Path

import pytest

from odomlearn.tools import docs_check

DOCS = docs_check.documents()
FAST = [p for p in DOCS if any(not b.slow for b in docs_check.blocks(p))]


def test_every_mark_parses_and_the_docs_have_runnable_blocks():
    marked = {p.name: docs_check.blocks(p) for p in DOCS}  # an unknown option or a bad fence raises here
    assert {"README.md", "bags.md", "deploy.md"} <= {n for n, bs in marked.items() if bs}
    assert any(b.slow for b in marked["bags.md"]) and any(not b.slow for b in marked["bags.md"])


def test_marks_blocks_commands_and_outputs(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text(
        "intro\n<!-- docs-check: run output -->\n```console\n$ echo one \\\n  two\nold\n$ printf 'a\\rb\\n' >&2\n"
        "stale\n```\n<!-- docs-check: run slow exit=3 -->\n```sh\nexit 3\n```\n```sh\nnot marked\n```\n"
    )
    first, second = docs_check.blocks(doc)
    assert (first.lang, first.output, first.slow, second.slow, second.exit) == ("console", True, False, True, 3)
    cmds = docs_check.commands(first)
    assert [c.text for c in cmds] == ["echo one \\\n  two", "printf 'a\\rb\\n' >&2"]
    assert [first.body[slice(*c.out)] for c in cmds] == [["old"], ["stale"]]
    assert docs_check.normalize(
        f"2026-01-02 03:04:05,678 INFO    x: in {tmp_path}/var\n\x1b[31mred\x1b[0m\n\n", tmp_path
    ) == [
        "INFO    x: in var",
        "red",
    ]
    results = docs_check.check_document(doc, tmp_path, slow=False, write=True)
    assert [r.ok for r in results] == [True, True]
    assert "$ echo one \\\n  two\none two\n$ printf 'a\\rb\\n' >&2\nb\n```" in doc.read_text()
    (results_all,) = [docs_check.check_document(doc, tmp_path, slow=True)]
    assert [r.ok for r in results_all] == [True, True, True]
    doc.write_text("<!-- docs-check: run often -->\n```sh\ntrue\n```\n")
    with pytest.raises(docs_check.DocsError, match="unknown docs-check option 'often'"):
        docs_check.blocks(doc)
    doc.write_text("<!-- docs-check: run -->\n```python\npass\n```\n")
    with pytest.raises(docs_check.DocsError, match="only ```sh and ```console"):
        docs_check.blocks(doc)


def test_a_failing_command_fails_the_check(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("<!-- docs-check: run -->\n```console\n$ false\n$ echo never\n```\n")
    (result,) = docs_check.check_document(doc, tmp_path)
    assert not result.ok and result.code == 1 and "FAILED (exit 1, expected 0)" in docs_check.report([result])


@pytest.mark.parametrize("doc", FAST, ids=[p.name for p in FAST])
def test_the_fast_blocks_run_as_written(doc: Path, tmp_path):
    results = docs_check.check_document(doc, tmp_path, slow=False)
    assert results and all(r.ok for r in results), docs_check.report(results)


def test_the_parameters_page_is_current():
    """docs/parameters.md is what the commands' own parsers say (regenerate: python -m
    odomlearn.tools.parameters --write)."""
    from odomlearn.tools import parameters

    assert parameters.PAGE.read_text() == parameters.page(), "docs/parameters.md is stale: regenerate it"
