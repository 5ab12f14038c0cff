"""Finding raw sources under an input root: sorted, relative posix keys, never leaving the root."""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Callable

from ..core.trajectory import SourceError
from ..store.source_files import Source

REFUSED = "refused"


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root)
        return True
    except (ValueError, RuntimeError, OSError):  # outside, or a symbolic link loop
        return False


def _link_problem(path: Path) -> str | None:
    """Why a symbolic link cannot be followed: a loop, or a dangling target; None when it resolves."""
    try:
        path.resolve(strict=True)
    except RuntimeError:
        return "symbolic link loop; not followed"
    except OSError as e:
        import errno

        if e.errno == errno.ELOOP:
            return "symbolic link loop; not followed"
        return "broken symbolic link"
    return None


def _not_regular(path: Path) -> str | None:
    """Why a file (after its link, if any) is not a regular file, or None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None  # reported as a broken or looping link
    if stat.S_ISREG(mode):
        return None
    kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file")
    return f"{kind}, not a regular file; skipped (reading it could block forever)"


def _excluded(path: Path, exclude: list[Path]) -> bool:
    try:
        rp = path.resolve()
    except (RuntimeError, OSError):
        return False
    return any(rp == e or e in rp.parents for e in exclude)


def discover(src: str | Path, is_file: Callable[[Path], bool], is_dir_source: Callable[[Path], bool] | None = None,
             exclude: list[str | Path] | None = None) -> tuple[Path, list[Source]]:
    """Sources under ``src`` (a folder, or one file / one source folder); returns (input root, sorted sources).

    ``is_file(path)`` says whether a file is a source; ``is_dir_source(path)`` whether a folder is one source
    (a ROS2 bag folder, a GNM trajectory folder), which is then not descended into. Symbolic links are never
    followed out of the root: such a link becomes a source refused with its reason, so the summary names it;
    so do link loops and files that are not regular files (FIFOs, sockets, devices). Folders in ``exclude`` (the
    output dataset, when it lies inside SRC) are never searched.
    """
    excl = []
    for e in exclude or []:
        try:
            excl.append(Path(e).resolve())
        except (RuntimeError, OSError):
            pass
    p = Path(src)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    if not os.access(p, os.R_OK):
        raise FileNotFoundError(f"{p}: not readable (check its permissions)")
    if not p.is_dir():
        root = p.parent.resolve()
        why = _not_regular(p)
        if why:
            return root, [Source(key=p.name, params={REFUSED: why})]
        return root, [Source(key=p.name, path=str(p.resolve()))]
    root = p.resolve()
    if is_dir_source is not None and is_dir_source(root):
        return root.parent, [Source(key=root.name, path=str(root))]
    found: list[Source] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        d = Path(dirpath)
        dirnames.sort()
        keep_dirs = []
        for name in dirnames:
            sub = d / name
            key = sub.relative_to(root).as_posix()
            if excl and _excluded(sub, excl):
                continue
            if sub.is_symlink() and _link_problem(sub):
                found.append(Source(key=key, params={REFUSED: _link_problem(sub)}))
                continue
            if sub.is_symlink():
                if is_dir_source is not None and is_dir_source(sub):
                    if _inside(sub, root):
                        found.append(Source(key=key, path=str(sub)))
                    else:
                        found.append(Source(key=key, params={REFUSED: f"symbolic link to {os.readlink(sub)}, "
                                                             f"outside the input root {root}; not followed"}))
                continue
            if is_dir_source is not None and is_dir_source(sub):
                found.append(Source(key=key, path=str(sub)))
            else:
                keep_dirs.append(name)
        dirnames[:] = keep_dirs
        for name in sorted(filenames):
            f = d / name
            if not is_file(f):
                continue
            key = f.relative_to(root).as_posix()
            if f.is_symlink() and _link_problem(f):
                found.append(Source(key=key, params={REFUSED: _link_problem(f)}))
                continue
            if f.is_symlink() and not _inside(f, root):
                found.append(Source(key=key, params={REFUSED: f"symbolic link to {os.readlink(f)}, outside the "
                                                     f"input root {root}; not followed"}))
                continue
            if not f.exists():
                found.append(Source(key=key, params={REFUSED: "broken symbolic link"}))
                continue
            if _not_regular(f):
                found.append(Source(key=key, params={REFUSED: _not_regular(f)}))
                continue
            found.append(Source(key=key, path=str(f)))
    return root, sorted(found, key=lambda s: s.key)


def check_refused(source: Source) -> None:
    if source.params.get(REFUSED):
        raise SourceError(source.key, source.params[REFUSED])


def safe_id(key: str) -> str:
    """A filesystem-safe trajectory id from a source key: extension dropped, '/' -> '__'."""
    stem = key
    for ext in (".hdf5", ".h5", ".bag", ".mcap", ".db3"):
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
            break
    stem = stem.replace("/", "__")
    return re.sub(r"[^A-Za-z0-9_.-]", "_", stem) or "traj"
