"""The command-line reference, generated from the Typer app.

``python -m metricnet_data.cli.docs > docs/cli.md`` writes docs/cli.md; ``tests/test_docs.py`` checks that the
committed file equals this module's output, so the reference always lists every command and flag the CLI has.
"""

from __future__ import annotations

import inspect
import sys
from collections.abc import Iterator

from typing import Any

import typer.main

from .main import app

HEADER = """# Command-line reference

Generated from the CLI itself by `python -m metricnet_data.cli.docs > docs/cli.md` (a test checks that this file
is current). Every command also prints its help with `--help`. Exit status everywhere: `0` success, `1` problems
found (`verify`), `2` bad usage or unreadable input (nothing written), `3` finished, but some sources, units or
episodes were rejected or failed (the rest is complete and valid, and each rejected one is named with its reason).

"""


def root_command() -> Any:
    """The click command tree behind the ``metricnet-data`` console script."""
    return typer.main.get_command(app)


def walk(cmd: Any, path: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    """Every command below ``cmd`` (groups first, then their subcommands), in name order, with its full name."""
    yield path, cmd
    if _is_group(cmd):
        for name in sorted(cmd.commands):
            sub = cmd.commands[name]
            if sub.hidden:
                continue
            yield from walk(sub, path + (name,))


def _clean(text: str | None) -> str:
    if not text:
        return ""
    text = inspect.cleandoc(text)
    # a line of "\\b" is click's no-rewrap marker, not text
    return "\n".join(line for line in text.splitlines() if line.strip() != "\\b").strip()


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _is_group(cmd: Any) -> bool:
    return hasattr(cmd, "commands")


def command_markdown(path: tuple[str, ...], cmd: Any) -> str:
    """One command's section: usage, help, then one table row per argument and option (as ``--help`` shows it)."""
    name = " ".join(("metricnet-data", *path))
    level = "#" * min(1 + len(path), 4)
    ctx = cmd.context_class(cmd, info_name=name)
    out = [f"{level} `{name}`", ""]
    help_text = _clean(cmd.help)
    if help_text:
        out += [help_text, ""]
    if _is_group(cmd):
        subs = [s for s in sorted(cmd.commands) if not cmd.commands[s].hidden]
        out += ["Commands: " + ", ".join(f"`{name} {s}`" for s in subs) + ".", ""]
        return "\n".join(out)
    usage = " ".join(cmd.collect_usage_pieces(ctx))
    out += ["```", f"{name} {usage}".rstrip(), "```", ""]
    args = [p for p in cmd.params if p.param_type_name == "argument"]
    opts = [p for p in cmd.params if p.param_type_name == "option" and not p.hidden]
    if args:
        out += ["| argument | help |", "|---|---|"]
        for a in args:
            record = a.get_help_record(ctx)
            names, help_cell = (record if record else (a.human_readable_name, ""))
            out.append(f"| `{_cell(names)}` | {_cell(_clean(help_cell))} |")
        out.append("")
    if opts:
        out += ["| option | help |", "|---|---|"]
        for o in opts:
            record = o.get_help_record(ctx)
            if not record:
                continue
            names, help_cell = record
            out.append(f"| `{_cell(names)}` | {_cell(_clean(help_cell))} |")
        out.append("")
    return "\n".join(out)


def render() -> str:
    """The whole reference as markdown."""
    parts = [HEADER]
    commands = list(walk(root_command()))[1:]
    parts.append("Commands: " + ", ".join(f"[`{' '.join(p)}`](#{_anchor(p)})" for p, _ in commands) + ".\n")
    for path, cmd in commands:
        parts.append(command_markdown(path, cmd))
    return "\n".join(parts).rstrip() + "\n"


def _anchor(path: tuple[str, ...]) -> str:
    """GitHub's anchor for a heading `` `metricnet-data a b` ``."""
    return "-".join(("metricnet-data", *path)).lower()


def main() -> None:
    sys.stdout.write(render())


if __name__ == "__main__":  # pragma: no cover
    main()
