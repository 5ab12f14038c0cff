"""Shared CLI helpers: exit codes and error printing."""

from __future__ import annotations

import functools

import typer

from ..progress import console

EXIT_OK, EXIT_PROBLEMS, EXIT_USAGE, EXIT_REJECTED = 0, 1, 2, 3


def fail(message: str, code: int = EXIT_USAGE):
    """Print ``error: message`` (as text: markup and terminal escape sequences in it are shown, not obeyed; long
    messages cut) and exit with ``code``."""
    from rich.text import Text

    from ..core.untrusted import plain

    console.print(Text("error: ", style="red") + Text(plain(message, 4000)), highlight=False)
    raise typer.Exit(code)


def user_errors(fn):
    """Turn the library's user-facing errors into a clear message and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from ..core.trajectory import SourceError
        from ..store.layout import DatasetError

        try:
            return fn(*a, **kw)
        except (DatasetError, SourceError, FileNotFoundError, ValueError) as e:
            fail(clean_message(str(e)))
        except OverflowError as e:  # a number too large for a float somewhere in a config: not a traceback
            fail(f"a configured number is too large ({e}); check the --set values and the pipeline file")
        except (IsADirectoryError, NotADirectoryError, FileExistsError, PermissionError) as e:
            fail(f"{e.filename or ''}: {e.strerror or e}" if getattr(e, "filename", None) else str(e))

    return wrapper


def clean_message(text: str) -> str:
    """An error re-raised from a DataLoader worker carries the worker's traceback in its text: keep the message."""
    marker = "Original Traceback (most recent call last):"
    if marker not in text:
        return text
    last = [ln for ln in text.split(marker, 1)[1].strip().splitlines() if ln.strip()][-1]
    return last.split(": ", 1)[1] if ": " in last and not last.startswith(" ") else last


def parse_sets(sets: list[str] | None) -> dict:
    """``--set a.b=1`` pairs into a nested dict (values parsed as YAML scalars, with no base-60 numbers: a ratio
    such as 4:3 stays text)."""
    import yaml

    from ..config import loads

    out: dict = {}
    for s in sets or []:
        if "=" not in s:
            fail(f"--set expects key=value, got {s!r}")
        k, v = s.split("=", 1)
        node = out
        parts = k.split(".")
        for i, p in enumerate(parts[:-1]):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                fail(f"--set {k}: {'.'.join(parts[:i + 1])} was set to a value, so it cannot have keys")
        try:
            value = loads(v)
        except yaml.YAMLError as e:
            fail(f"--set {k}: {v[:40]!r} is not a YAML value ({getattr(e, 'problem', None) or e})")
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string: numbers are numbers here
            try:
                value = float(value) if any(c in value for c in ".eE") else int(value)
            except ValueError:
                pass
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 1 << 63:
            fail(f"--set {k}: {v[:40]}{'...' if len(v) > 40 else ''} is too large a number (at most 2**63 - 1)")
        node[parts[-1]] = value
    return out
