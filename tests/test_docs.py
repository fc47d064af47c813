"""The documentation holds together: README.md stays a first page, every relative link in it and in
docs/ reaches a file (and a heading, where it names one), nothing points outside the repository
but the data locator's default, and the reference pages name every command option, channel,
session setting and parameter the code has.

The checkers take a folder, so the tests at the end run them on a small broken tree too: a checker
that cannot fail would pass a broken tree as well as a good one.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 250
# The data locator's default is the dataset folder beside the repository: the one reference to a
# folder outside it that has to stay (pipeline/models/data.py spells it).
OUTSIDE = "../shared"
OUTSIDE_ALLOWED = {"pipeline/models/data.py"}

_FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
_INLINE_CODE = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.M)


def _prose(text: str) -> str:
    """Markdown without its code blocks and inline code, where a bracket is not a link."""
    return _INLINE_CODE.sub("", _FENCE.sub("", text))


def slug(heading: str) -> str:
    """A heading's anchor as GitHub makes it: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*]|<[^>]+>", "", heading).strip().lower()
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # a link in a heading keeps its text
    return re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", text))


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for heading in _HEADING.findall(_FENCE.sub("", path.read_text(encoding="utf-8"))):
        base = slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def markdown_files(root: Path) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def broken_links(root: Path) -> list[str]:
    """Every relative link of README.md and docs/ that reaches no file, or no heading of it."""
    broken = []
    for page in markdown_files(root):
        for target in _LINK.findall(_prose(page.read_text(encoding="utf-8"))):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # https:, mailto:, ...
                continue
            file_part, _, anchor = target.partition("#")
            dest = (page.parent / file_part).resolve() if file_part else page
            where = f"{page.relative_to(root)}: ({target})"
            if not dest.exists():
                broken.append(f"{where} reaches no file")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                broken.append(f"{where} names no heading of {dest.relative_to(root)}")
    return broken


def outside_references(root: Path) -> list[str]:
    """Files of README.md, docs/, pipeline/ and stages/ that mention the outside folder."""
    files = [root / "README.md", *(p for d in ("docs", "pipeline", "stages") for p in (root / d).rglob("*")
                                    if p.is_file() and "__pycache__" not in p.parts)]
    found = []
    for path in files:
        rel = path.relative_to(root).as_posix()
        if rel not in OUTSIDE_ALLOWED and OUTSIDE in path.read_bytes().decode("utf-8", "replace"):
            found.append(rel)
    return found


# --- the repository -------------------------------------------------------------------------


def test_readme_is_a_first_page():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines; move detail into docs/"


def test_readme_starts_with_the_two_commands_the_makefile_has():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    first_block = re.search(r"```sh\n(.*?)```", text, re.S)
    assert first_block and text.index("```sh") < text.index("\n## "), "README.md must open with its set-up commands"
    commands = [line.split("#")[0].strip() for line in first_block.group(1).splitlines()]
    assert commands == ["make run", "make test"]
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    run = re.search(r"^run:.*\n((?:\t.*\n)+)", makefile, re.M)
    assert run and "pipeline run --stage all" in run.group(1), "make run is no longer `pipeline run --stage all`"
    assert "pipeline run --stage all" in first_block.group(1)
    assert re.search(r"^test:", makefile, re.M)


def test_every_relative_link_resolves():
    assert broken_links(ROOT) == []


def test_nothing_points_outside_the_repository_but_the_data_locator():
    assert outside_references(ROOT) == []
    assert OUTSIDE in (ROOT / "pipeline" / "models" / "data.py").read_text(encoding="utf-8")


def test_the_commands_reference_names_every_subcommand_and_option():
    from pipeline.cli import build_parser

    page = (ROOT / "docs" / "reference" / "commands.md").read_text(encoding="utf-8")
    missing = []

    def walk(parser: argparse.ArgumentParser, path: list[str]) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if subs:
            for name, sub in subs[0].choices.items():
                walk(sub, path + [name])
            return
        heading = "### `" + " ".join(["pipeline", *path]) + "`"
        if heading not in page:
            missing.append(heading)
            return
        section = page.split(heading, 1)[1].split("\n### ", 1)[0]
        for action in parser._actions:
            for option in action.option_strings:
                if option not in ("-h", "--help") and f"`{option}" not in section and f", {option}" not in section:
                    missing.append(f"{' '.join(path)} {option}")

    walk(build_parser(), [])
    assert missing == [], "docs/reference/commands.md: regenerate it from `pipeline ... --help`"


def test_the_channels_reference_names_every_topic():
    from pipeline import catalogue

    page = (ROOT / "docs" / "reference" / "channels.md").read_text(encoding="utf-8")
    assert [t for t in catalogue.ALL if f"`{t}`" not in page] == []


def test_the_settings_and_parameters_references_name_every_one():
    from pipeline.live.engine import LiveParams
    from pipeline.robot.session import Session
    from stages import registry

    settings = (ROOT / "docs" / "reference" / "session-settings.md").read_text(encoding="utf-8")
    assert [f.name for f in dataclasses.fields(Session) if f"`{f.name}`" not in settings] == []
    from pipeline.safety import Safety

    assert [f.name for f in dataclasses.fields(Safety) if f"| `{f.name}` |" not in settings] == []
    params = (ROOT / "docs" / "reference" / "parameters.md").read_text(encoding="utf-8")
    names = [f"{s.name}.{f.name}" for s in registry() for f in dataclasses.fields(s.params)]
    names += [f"live.{f.name}" for f in dataclasses.fields(LiveParams)]
    assert [n for n in names if f"`{n}`" not in params] == []


# --- the checkers can fail ------------------------------------------------------------------


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    (tmp_path / "docs" / "guide").mkdir(parents=True)
    (tmp_path / "pipeline" / "models").mkdir(parents=True)
    (tmp_path / "stages").mkdir()
    (tmp_path / "pipeline" / "models" / "data.py").write_text(f'"""{OUTSIDE}/data/thoracoscapular"""\n')
    (tmp_path / "README.md").write_text("# Title\n\nSee [the guide](docs/guide/a.md#the-part).\n")
    (tmp_path / "docs" / "guide" / "a.md").write_text("# A\n\n## The part\n\n`[not a link](nowhere.md)`\n"
                                                      "[back](../../README.md) [self](#a)\n")
    return tmp_path


def test_the_checkers_pass_a_sound_tree(tree):
    assert broken_links(tree) == []
    assert outside_references(tree) == []


def test_a_missing_file_a_missing_heading_and_an_outside_reference_are_found(tree):
    (tree / "docs" / "guide" / "a.md").write_text("# A\n\n[gone](b.md) [wrong part](../../README.md#nothing)\n"
                                                  "![figure](../figures/missing.png)\n")
    (tree / "stages" / "s.py").write_text(f"# the method: {OUTSIDE}/docs/rmr-method.md\n")
    broken = broken_links(tree)
    assert len(broken) == 4, broken  # README's anchor now names no heading, and the three above
    assert any("(b.md) reaches no file" in b for b in broken)
    assert any("names no heading of README.md" in b for b in broken)
    assert any("missing.png" in b for b in broken)
    assert outside_references(tree) == ["stages/s.py"]


def test_headings_anchor_as_github_makes_them():
    assert slug("Activations against EMG: the thesis' Table I (`validate emg`)") == \
        "activations-against-emg-the-thesis-table-i-validate-emg"
    assert slug('What "nothing is half-written" means') == "what-nothing-is-half-written-means"
    assert slug("Credit (CC BY 4.0)") == "credit-cc-by-40"
