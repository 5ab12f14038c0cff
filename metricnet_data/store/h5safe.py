"""HDF5 files that hold all their data inside themselves: no external or soft links, no external raw storage, no
virtual datasets. Any of these would let a crafted file make a reader copy bytes from another local file (a
shard's ``position`` read from ``/etc/passwd``, a trajectory group linked in from a foreign file). Used by the
RECON reader on raw sources and by the shard reader on datasets (``eval sim``, ``train``, ``verify``)."""

from __future__ import annotations

import h5py


def foreign_objects(f: h5py.File | h5py.Group) -> list[str]:
    """What in ``f`` reaches outside the file (empty when nothing does), one phrase per object."""
    bad: list[str] = []

    def link(name, lk):
        if isinstance(lk, h5py.ExternalLink):
            bad.append(f"{name} is an external link to {lk.filename}:{lk.path}")
        elif isinstance(lk, h5py.SoftLink):
            bad.append(f"{name} is a soft link to {lk.path}")
        elif not isinstance(lk, h5py.HardLink):
            bad.append(f"{name} is a user-defined link")

    f.visititems_links(link)

    def obj(name, o):
        if isinstance(o, h5py.Dataset):
            if o.external:
                bad.append(f"{name} keeps its data in external files ({', '.join(str(e[0]) for e in o.external)})")
            elif o.is_virtual:
                bad.append(f"{name} is a virtual dataset (its data comes from other files)")

    f.visititems(obj)
    return bad


def describe(bad: list[str]) -> str:
    return f"refused: {bad[0]}" + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else "")
