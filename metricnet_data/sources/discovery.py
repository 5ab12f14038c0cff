"""Finding raw sources under an input root: sorted, relative posix keys, never leaving the root."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Callable

from ..core.trajectory import SourceError
from ..store.builder import Source

REFUSED = "refused"


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root)
        return True
    except ValueError:
        return False


def discover(src: str | Path, is_file: Callable[[Path], bool], is_dir_source: Callable[[Path], bool] | None = None,
             ) -> tuple[Path, list[Source]]:
    """Sources under ``src`` (a folder, or one file / one source folder); returns (input root, sorted sources).

    ``is_file(path)`` says whether a file is a source; ``is_dir_source(path)`` whether a folder is one source
    (a ROS2 bag folder, a GNM trajectory folder), which is then not descended into. Symbolic links are never
    followed out of the root: such a link becomes a source refused with its reason, so the summary names it.
    """
    p = Path(src)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    if not os.access(p, os.R_OK):
        raise FileNotFoundError(f"{p}: not readable (check its permissions)")
    if p.is_file():
        root = p.parent.resolve()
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
            if f.is_symlink() and not _inside(f, root):
                found.append(Source(key=key, params={REFUSED: f"symbolic link to {os.readlink(f)}, outside the "
                                                     f"input root {root}; not followed"}))
                continue
            if not f.exists():
                found.append(Source(key=key, params={REFUSED: "broken symbolic link"}))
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
