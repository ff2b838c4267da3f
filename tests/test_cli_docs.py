"""docs/cli.md is what `--help` prints, and every `cds ...` line in the docs is a real command
with flags it accepts."""

from __future__ import annotations

import importlib.util
import inspect
import re
import shlex
from pathlib import Path

import click
import pytest

from cds.cli import cli

ROOT = Path(__file__).resolve().parents[1]
GEN = ROOT / "docs" / "gen_cli.py"


def _gen():
    spec = importlib.util.spec_from_file_location("cds_gen_cli", GEN)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def doc_files() -> list[Path]:
    """README.md and docs/*.md, less the generated reference itself."""
    return [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "cli.md")]


# ----------------------------------------------------------------------------- extraction
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
CDS_START = re.compile(r"^(?:\$\s+)?cds\s")


def invocations(text: str) -> list[tuple[int, str]]:
    """(line number, command) for every `cds ...` command: lines of fenced code blocks that
    start with ``cds `` (with their ``\\``- or indent-continued lines) and inline code spans
    that start with ``cds ``."""
    out: list[tuple[int, str]] = []
    lines = text.splitlines()
    in_code = False
    current: tuple[int, str] | None = None
    for no, line in enumerate(lines, 1):
        if FENCE.match(line):
            if current:
                out.append(current)
                current = None
            in_code = not in_code
            continue
        if in_code:
            stripped = line.strip()
            if current and (current[1].endswith("\\") or (line[:1].isspace() and stripped[:1] in "[-")):
                current = (current[0], current[1].rstrip("\\") + " " + stripped)
                continue
            if current:
                out.append(current)
                current = None
            if CDS_START.match(stripped):
                current = (no, re.sub(r"^\$\s+", "", stripped))
        else:
            for m in INLINE.finditer(line):
                if CDS_START.match(m.group(1).strip() + " "):
                    out.append((no, m.group(1).strip()))
    if current:
        out.append(current)
    return out


def _strip_comment(cmd: str) -> str:
    return re.split(r"\s#", cmd, maxsplit=1)[0].strip()


def _is_placeholder(token: str) -> bool:
    """RUN, ID, <command>, [...], ...: not a literal command name."""
    return not re.fullmatch(r"[a-z][a-z0-9_-]*", token)


def check_invocation(cmd: str) -> list[str]:
    """Problems with one documented command line (empty: it is fine)."""
    cmd = _strip_comment(cmd)
    cmd = re.split(r"\s\|\s|\s&&\s|\s;\s|\s>\s", cmd, maxsplit=1)[0]  # shell pipes and chains
    try:
        tokens = shlex.split(cmd)
    except ValueError:
        tokens = cmd.split()
    assert tokens[0] == "cds"
    command: click.Command = cli
    path = ["cds"]
    rest = tokens[1:]
    while isinstance(command, click.Group) and rest and not rest[0].startswith("-"):
        name = rest[0]
        if name not in command.commands:
            if _is_placeholder(name):
                return []  # `cds COMMAND --help`, `cds <cmd>`: nothing literal to check
            return [f"`{' '.join(path)}` has no command {name!r} (it has {', '.join(sorted(command.commands))})"]
        command = command.commands[name]
        path.append(name)
        rest = rest[1:]
    accepted = {"--help", "-h"}
    for p in command.params:
        if isinstance(p, click.Option):
            accepted.update(p.opts)
            accepted.update(p.secondary_opts)
    problems = []
    # every flag, including those inside [...] and a|b alternatives
    for flag in re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", " ".join(rest)):
        if flag not in accepted:
            problems.append(f"`{' '.join(path)}` has no option {flag} (it has {', '.join(sorted(accepted))})")
    return problems


# ----------------------------------------------------------------------------- tests
def test_cli_md_is_what_help_prints():
    gen = _gen()
    expected = gen.render(cli)
    actual = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert actual == expected, "docs/cli.md is out of date: run python docs/gen_cli.py"


def test_cli_md_lists_every_command_with_its_usage_and_options():
    gen = _gen()
    text = gen.render(cli)
    paths = [p for p, _ in gen.walk(cli)]
    assert ("cohort", "generate") in paths and ("train",) in paths
    for path, cmd in gen.walk(cli):
        name = " ".join(("cds", *path))
        assert f"\n## {name}\n" in text
        assert f"Usage: {name} [OPTIONS]" in text
        for p in cmd.params:
            if isinstance(p, click.Option) and not p.hidden:
                assert p.opts[-1] in text, (name, p.opts)


def test_extraction_finds_block_inline_and_continued_commands():
    text = ("intro `cds explain --run latest --stay 1` and `cds/train.py`\n"
            "```bash\n"
            "pip install -e .\n"
            "cds train --cohort synth_200 [--steps N]\n"
            "          [--out runs]   # comment --not-a-flag\n"
            "$ cds audit --run latest \\\n"
            "    --json\n"
            "```\n"
            "cds train --outside-code\n")
    got = invocations(text)
    assert [n for n, _ in got] == [1, 4, 6]
    assert got[1][1] == "cds train --cohort synth_200 [--steps N] [--out runs]   # comment --not-a-flag"
    assert got[2][1] == "cds audit --run latest  --json"
    assert check_invocation(got[1][1]) == []
    assert check_invocation(got[2][1]) == []


def test_checker_rejects_unknown_commands_and_flags():
    assert check_invocation("cds explain --run latest --stay 1 --bogus")[0].startswith(
        "`cds explain` has no option --bogus")
    assert "has no command 'frobnicate'" in check_invocation("cds frobnicate --x")[0]
    assert "has no command 'nope'" in check_invocation("cds cohort nope")[0]
    # alternatives and placeholders
    assert check_invocation("cds report --run RUN [--stay ID ...|--split test|--all] [--jobs N]") == []
    assert len(check_invocation("cds report --run RUN [--stay ID|--splits test]")) == 1
    assert check_invocation("cds COMMAND --help") == []
    assert check_invocation("cds train --cohort synth_200 | tail -n 1") == []


@pytest.mark.parametrize("path", doc_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_documented_commands_exist_with_their_flags(path):
    problems = [f"{path.relative_to(ROOT)}:{no}: {msg}  [{cmd}]"
                for no, cmd in invocations(path.read_text(encoding="utf-8"))
                for msg in check_invocation(cmd)]
    assert not problems, "\n".join(problems)


def notebook_markdown(path: Path) -> str:
    import nbformat

    nb = nbformat.read(path, as_version=4)
    return "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")


@pytest.mark.parametrize("path", sorted((ROOT / "notebooks").glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_commands_exist_with_their_flags(path):
    found = invocations(notebook_markdown(path))
    assert found, f"{path.name} shows no cds command"
    problems = [f"{path.name}: {msg}  [{cmd}]" for _, cmd in found for msg in check_invocation(cmd)]
    assert not problems, "\n".join(problems)


def test_readme_shows_cds_commands():
    found = invocations((ROOT / "README.md").read_text(encoding="utf-8"))
    assert len(found) >= 10  # the README's cohort, train, explain, recommend, audit and report lines


def test_short_help_is_one_plain_sentence():
    """Group listings show each command's first sentence; click versions differ in where they
    cut one that holds an inner ". " (abbreviations such as "e.g."), so none may hold one."""
    gen = _gen()
    for path, cmd in gen.walk(cli):
        first = inspect.cleandoc(cmd.help or "").split("\n\n")[0].replace("\n", " ")
        assert first.endswith("."), (path, first)
        assert ". " not in first[:-1], (path, first)
        assert cmd.get_short_help_str(limit=gen.WIDTH) == first, (path, first)
