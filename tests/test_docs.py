"""docs/cli.md names every command that ``flowverify --help`` lists and, in that command's own
section, every option its ``--help`` prints, so the page cannot fall behind the command line."""

import argparse
import contextlib
import io
import re
from pathlib import Path

import pytest

from flowverify.cli import build_parser, main

DOCS = Path(__file__).resolve().parents[1] / "docs"
# an option line of argparse's help: "  -o OUTPUT, --output OUTPUT" or "  --iou IOU   text"
OPTION_LINE = re.compile(r"^\s{2,}(?:(-\w)[^,\n]*,\s)?(--[a-z][a-z0-9-]*)", re.M)


def _commands(parser: argparse.ArgumentParser, parent: tuple = ()) -> list[tuple[str, ...]]:
    """Every command the parser's help lists, sub-commands (``bench generate``) too."""
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += [(*parent, name), *_commands(sub, (*parent, name))]
    return found


COMMANDS = _commands(build_parser())


def _help(*command: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as done:
        main([*command, "--help"])
    assert done.value.code == 0
    return out.getvalue()


def test_the_help_lists_the_commands():
    text = _help()
    names = [c[0] for c in COMMANDS]
    assert {"evaluate", "verify", "enroll", "detect", "demo", "serve", "bench"} <= set(names)
    assert all(name in text for name in names) and ("bench", "generate") in COMMANDS


def _sections() -> list[str]:
    """docs/cli.md cut at its headings, one piece per heading."""
    return re.split(r"^#+ ", (DOCS / "cli.md").read_text(), flags=re.M)


def _intro() -> str:
    """docs/cli.md before its first command group."""
    return re.split(r"^## ", (DOCS / "cli.md").read_text(), flags=re.M)[0]


def _section(command: tuple[str, ...]) -> str:
    """The text of docs/cli.md's sections whose heading names ``flowverify COMMAND``."""
    name = f"`flowverify {' '.join(command)}"
    return "\n".join(s for s in _sections() if name in s.split("\n", 1)[0])


def _named(option: str, text: str) -> bool:
    return re.search(rf"(?<![\w-]){option}(?![\w-])", text) is not None


def _options(*command: str) -> list[tuple[str, str]]:
    """(short, long) of every option the command's ``--help`` prints (short may be '')."""
    return [(s, o) for s, o in OPTION_LINE.findall(_help(*command)) if o != "--help"]


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_cli_md_names_the_command_and_its_options(command):
    text = _section(command)
    assert text, f"docs/cli.md has no heading naming `flowverify {' '.join(command)}`"
    # the options of ``flowverify`` itself, which every command takes, are named once, in the
    # page's introduction
    common = {o for _, o in _options()}
    intro = _intro()
    missing = [
        o
        for s, o in _options(*command)
        if not any(_named(x, text) or (o in common and _named(x, intro)) for x in (o, s) if x)
    ]
    assert not missing, f"docs/cli.md does not name {missing} of `flowverify {' '.join(command)}`"


def test_a_missing_option_is_found():
    # the check reads the section itself: an option written elsewhere on the page does not count
    assert _named("--iou", _section(("evaluate",)))
    assert not _named("--rescore", _section(("evaluate",)))
    assert _named("--quiet", _intro()) and not _named("--quiet", _section(("evaluate",)))


@pytest.mark.parametrize(
    "page", ["README.md", "CHANGELOG.md", *sorted(p.name for p in DOCS.glob("*.md"))]
)
def test_relative_links_resolve(page):
    path = DOCS.parent / page if (DOCS.parent / page).exists() else DOCS / page
    links = re.findall(r"\]\(([^)#:\s]+)(?:#[^)]*)?\)", path.read_text())
    broken = [link for link in links if not (path.parent / link).exists()]
    assert not broken, f"{page}: links to missing files {broken}"


def test_architecture_md_names_every_module():
    """docs/architecture.md's tables name exactly the package's modules."""
    package = DOCS.parent / "src" / "flowverify"
    modules = {p.relative_to(package).as_posix() for p in package.rglob("*.py")}
    named = set(re.findall(r"^\| `([\w/]+\.py)` \|", (DOCS / "architecture.md").read_text(), re.M))
    assert named == modules, f"missing: {sorted(modules - named)}; gone: {sorted(named - modules)}"
