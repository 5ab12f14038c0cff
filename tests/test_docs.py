"""The documentation agrees with the software: the generated CLI reference is current, every command and flag the
README and docs/ name exists, every relative link resolves, no page names a file a clone lacks, and no page
describes how the code was written instead of what it does."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from metricnet_data.cli import docs as cli_docs

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# flags of other programs that the pages show beside ours (pip, torchrun, ray, conda, make, chromium, pytest, ...)
FOREIGN_FLAGS = {
    "--index-url", "--extra-index-url", "--standalone", "--nproc_per_node", "--nnodes", "--node_rank",
    "--rdzv_backend", "--rdzv_endpoint", "--head", "--num-cpus", "--address", "--logdir", "--headless",
    "--no-sandbox", "--disable-gpu", "--screenshot", "--window-size", "--version", "--upgrade", "--no-deps",
    "--disable-background-networking", "--output_dir", "--durations", "--dist",
}
# the options of the scripts in benchmarks/ (argparse), which the pages name beside their commands
BENCHMARK_FLAGS = {m.group(1) for f in sorted((ROOT / "benchmarks").glob("*.py"))
                   for m in re.finditer(r"add_argument\(\s*[\"'](--[\w-]+)", f.read_text())}


def _cli_tree() -> dict[tuple[str, ...], set[str]]:
    """Every command path (``("eval", "sim")``) -> the option names it accepts (``--help`` included)."""
    out = {}
    for path, cmd in cli_docs.walk(cli_docs.root_command()):
        names = {"--help"}
        for p in cmd.params:
            if p.param_type_name == "option":
                names.update(p.opts)
                names.update(getattr(p, "secondary_opts", ()) or ())
        out[path] = names
    return out


TREE = _cli_tree()
ALL_FLAGS = set().union(*TREE.values())


def _text(page: Path) -> str:
    return page.read_text(encoding="utf-8")


def _command_lines(text: str):
    """Each ``metricnet-data ...`` invocation in a page: code blocks (continuation lines joined) and inline code."""
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)
    lines = []
    for b in blocks:
        lines += b.replace("\\\n", " ").splitlines()
    prose = re.sub(r"```[a-z]*\n.*?```", "", text, flags=re.S)
    indented = [m.group(1) for m in re.finditer(r"^    (metricnet-data .*)$", prose, flags=re.M)]
    lines += indented
    lines += re.findall(r"`([^`\n]*metricnet-data [^`\n]*)`", prose)
    for line in lines:
        for m in re.finditer(r"(?<![\w/.-])metricnet-data((?: +[^\s|;&#`]+)*)", line):
            yield line.strip(), m.group(1)


def _resolve(words: list[str]) -> tuple[tuple[str, ...], list[str]]:
    path: tuple[str, ...] = ()
    i = 0
    while i < len(words) and path + (words[i],) in TREE:
        path += (words[i],)
        i += 1
    return path, words[i:]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_command_and_flag_a_page_names_exists(page):
    problems = []
    for line, tail in _command_lines(_text(page)):
        try:
            words = shlex.split(tail, comments=True)
        except ValueError:
            words = tail.split()
        if not words or words[0].startswith(("--", "[", "<", "{", "...")) or words[0].isupper():
            if words and words[0].startswith("--") and words[0] not in TREE[()]:
                problems.append(f"{line}: {words[0]} is not an option of metricnet-data")
            continue
        path, rest = _resolve(words)
        if not path:
            problems.append(f"{line}: no command {words[0]!r}")
            continue
        cmd = TREE[path]
        children = [p for p in TREE if len(p) == len(path) + 1 and p[:len(path)] == path]
        if children and rest and (rest[0].startswith("{") or rest[0].isupper()):  # `ingest SOURCE SRC`: any of them
            cmd = set().union(*(TREE[c] for c in children))
        is_group = any(len(p) > len(path) and p[:len(path)] == path for p in TREE)
        if is_group and rest and re.fullmatch(r"[a-z][a-z0-9-]*", rest[0]):
            problems.append(f"{line}: {' '.join(path)} has no subcommand {rest[0]!r}")
        for w in rest:
            flag = w.split("=", 1)[0]
            if re.fullmatch(r"--[a-z][a-z0-9-]*", flag) and flag not in cmd:
                problems.append(f"{line}: {' '.join(path)} has no option {flag}")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_flag_a_page_names_is_an_option_of_some_command(page):
    text = _text(page)
    flags = set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9_-]*[a-z0-9])", text))
    unknown = sorted(f for f in flags if f not in ALL_FLAGS and f not in FOREIGN_FLAGS | BENCHMARK_FLAGS)
    assert not unknown, f"{page.name} names options no command has: {unknown}"


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    h = heading.strip().lower()
    h = re.sub(r"[^\w\- ]", "", h)
    return h.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", _text(page), flags=re.S)
    seen: dict[str, int] = {}
    out = set()
    for m in re.finditer(r"^#{1,6} +(.+?) *$", text, flags=re.M):
        s = _slug(m.group(1))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    text = re.sub(r"```.*?```", "", _text(page), flags=re.S)
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.exists():
            broken.append(target)
            continue
        if not str(dest).startswith(str(ROOT)):
            broken.append(f"{target} (outside the repository)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target} (no heading with that anchor)")
    assert not broken, f"{page.name}: {broken}"


# files of the design folder beside the checkout, which a clone does not have
NOT_IN_A_CLONE = re.compile(r"\.\./shared|metricnet\.tex|specs/method\.md|specs/datasets\.md|DESIGN\.md|STYLE\.md")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_no_page_names_a_file_a_clone_lacks(page):
    hits = [m.group(0) for m in NOT_IN_A_CLONE.finditer(_text(page))]
    assert not hits, f"{page.name} names {hits}"


# the check, literally: grep -riE "session [0-9]|issue [0-9]|lent|this tree" README.md docs/
HISTORY = re.compile(r"session [0-9]|issue [0-9]|lent|this tree", re.I)


@pytest.mark.parametrize("page", [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*"))], ids=lambda p: p.name)
def test_no_page_describes_how_the_code_was_written(page):
    if not page.is_file():
        return
    lines = [f"{i}: {line.strip()[:100]}" for i, line in enumerate(page.read_text(errors="replace").splitlines(), 1)
             if HISTORY.search(line)]
    assert not lines, f"{page.name}:\n" + "\n".join(lines)


def test_the_cli_reference_is_current():
    committed = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    assert committed == cli_docs.render(), (
        "docs/cli.md is out of date: run `python -m metricnet_data.cli.docs > docs/cli.md`")


def test_the_cli_reference_lists_every_command_and_option():
    text = cli_docs.render()
    for path, flags in TREE.items():
        if path:
            assert f"`metricnet-data {' '.join(path)}`" in text
    sim = text.split("### `metricnet-data eval sim`", 1)[1].split("\n## ", 1)[0]
    for flag in ("--samples", "--v-max", "--rate", "--limit", "--trajectory-plots", "--scale"):
        assert f"`{flag} " in sim
