"""Write docs/cli.md, the command-line reference, from the ``--help`` of every cds command.

    python docs/gen_cli.py           # rewrite docs/cli.md
    python docs/gen_cli.py --check   # exit 1 if docs/cli.md differs from the current --help

The text is what ``cds ... --help`` prints, at a fixed width of 100 columns so the file does
not depend on the terminal it was generated in. tests/test_cli_docs.py checks that the file
in the repository is the one this script writes.
"""

from __future__ import annotations

import inspect
import sys
from pathlib import Path

import click
from click.testing import CliRunner

WIDTH = 100
CLI_MD = Path(__file__).resolve().parent / "cli.md"
HEADER = """\
# Command-line reference

Generated from `--help` by `python docs/gen_cli.py`; do not edit by hand (the test suite
checks that this file matches the installed commands). Every command also takes `-h`.
The walk-through of a whole workflow is in [guide.md](guide.md).
"""


def walk(group: click.Command, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], click.Command]]:
    """Every command under ``group``, depth first, subcommands in the order ``--help`` lists them."""
    out = [(path, group)]
    if isinstance(group, click.Group):
        ctx = click.Context(group)
        for name in group.list_commands(ctx):
            out.extend(walk(group.get_command(ctx, name), (*path, name)))
    return out


def help_text(root: click.Command, path: tuple[str, ...]) -> str:
    """What ``cds <path> --help`` prints at WIDTH columns."""
    res = CliRunner().invoke(root, [*path, "--help"], prog_name="cds", terminal_width=WIDTH)
    if res.exit_code != 0:
        raise RuntimeError(f"cds {' '.join(path)} --help exited with {res.exit_code}: {res.output}")
    return res.output.rstrip() + "\n"


def anchor(path: tuple[str, ...]) -> str:
    return "-".join(("cds", *path))


def render(root: click.Command | None = None) -> str:
    if root is None:
        from cds.cli import cli as root
    commands = walk(root)
    lines = [HEADER, "## Commands", ""]
    for path, cmd in commands:
        name = " ".join(("cds", *path))
        summary = " ".join(inspect.cleandoc(cmd.help or "").split("\n\n")[0].split())
        indent = "  " * max(0, len(path) - 1)
        lines.append(f"{indent}- [`{name}`](#{anchor(path)}) — {summary}")
    lines.append("")
    for path, _ in commands:
        name = " ".join(("cds", *path))
        lines += [f"## {name}", "", "```text", help_text(root, path).rstrip("\n"), "```", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    if argv == ["--check"]:
        if not CLI_MD.exists() or CLI_MD.read_text(encoding="utf-8") != text:
            print(f"{CLI_MD} is out of date: run python docs/gen_cli.py", file=sys.stderr)
            return 1
        return 0
    if argv:
        print(__doc__, file=sys.stderr)
        return 2
    tmp = CLI_MD.with_suffix(".md.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(CLI_MD)
    print(f"wrote {CLI_MD}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
