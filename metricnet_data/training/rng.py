"""Random state a checkpoint carries: the policies' training generator and the global torch / numpy / python
RNGs, saved and restored so that a resumed run ends with the weights of an uninterrupted one."""

from __future__ import annotations

import random

import numpy as np
import torch



def rng_state(gen: torch.Generator) -> dict:
    np_state = np.random.get_state()
    st = {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": _py_state_to_tensor(random.getstate()),
        "train_gen": gen.get_state(),
    }
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _py_state_to_tensor(s):
    version, internal, gauss = s
    return {"version": int(version), "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss": (float(gauss) if gauss is not None else None)}


def set_rng_state(st: dict, gen: torch.Generator) -> None:
    torch.set_rng_state(st["torch"])
    n = st["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    p = st["python"]
    random.setstate((p["version"], tuple(int(x) for x in p["internal"].tolist()), p["gauss"]))
    gen.set_state(st["train_gen"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
