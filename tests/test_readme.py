"""The README and docs/ tell the truth: generated parts match the code, every link
resolves, the README stays a manual (short, no dates, no commit hashes)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from rigs.reference import replace_reference

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]
DATE = re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b")
# A word of 7 to 40 hex digits with at least one digit and one letter: a commit hash.
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def test_rig_reference_in_the_docs_is_current():
    page = ROOT / "docs/rigs.md"
    text = page.read_text()
    assert replace_reference(text) == text, "run: python -m rigs.reference --update docs/rigs.md"


def test_readme_is_a_manual_of_at_most_400_lines():
    text = README.read_text()
    assert len(text.splitlines()) <= 400
    for command in ("make demo", "make test", "make bench", "--rig", "slf-reconstruct",
                    "slf-estimate", "slf-render", "slf-view", "import-scans",
                    "calibrate-intrinsics"):  # fmt: skip
        assert command in text, command


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_no_dates_or_commit_hashes(page):
    text = page.read_text()
    # The rig reference quotes sha256 digests of file formats; those are not commits.
    text = re.sub(r"sha256:[0-9a-f]+", "", text)
    assert not DATE.findall(text), f"{page.name}: dates {DATE.findall(text)[:5]}"
    assert not HASH.findall(text), f"{page.name}: commit hashes? {HASH.findall(text)[:5]}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    broken = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue  # a web address, or an anchor in the same page
        path = (page.parent / target.split("#", 1)[0]).resolve()
        if not path.exists():
            broken.append(target)
    assert not broken, f"{page.name}: links to nothing: {broken}"


def test_the_headline_table_is_the_benchmarks_own():
    from tests.bench.headline import END, START, headline_markdown

    results = ROOT / "bench-results"
    text = README.read_text()
    assert START in text and END in text
    table = text.split(START, 1)[1].split(END, 1)[0].strip()
    assert table.startswith("| session (benchmark) |") and table.count("\n") >= 3
    if not ((results / "demo.md").is_file() or (results / "front.md").is_file()):
        pytest.skip("no bench-results/ here to compare with (make bench writes them)")
    assert table == headline_markdown(results), (
        "run: python -m tests.bench.headline --update README.md"
    )


def test_the_command_table_names_every_installed_command():
    from render.commands_doc import SECTIONS

    text = README.read_text()
    for name in SECTIONS:
        assert f"`{name} SESSION" in text, name


def _readme_commands() -> list[str]:
    """Every ``slf-*`` line of the README's shell blocks, without its comment."""
    blocks = re.findall(r"```sh\n(.*?)```", README.read_text(), flags=re.S)
    lines = [line.split("  #")[0].strip() for block in blocks for line in block.splitlines()]
    return [line for line in lines if line.startswith("slf-")]


def test_every_command_in_the_readme_parses_with_its_commands_own_parser():
    """The README's commands are the commands' own: each line is parsed by the parser
    the command builds (a renamed or removed flag fails here)."""
    import shlex

    from render.commands_doc import command_parsers

    parsers = command_parsers()
    lines = _readme_commands()
    assert len(lines) >= 12
    for line in lines:
        name, *argv = shlex.split(line)
        parser = parsers[name]
        # slf-capture has subcommands, which argparse parses only in order (as it does).
        parse = parser.parse_args if name == "slf-capture" else parser.parse_intermixed_args
        try:
            parse(argv)
        except SystemExit:
            pytest.fail(f"README: {line!r} does not parse as {name}'s command line")
