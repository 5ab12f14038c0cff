"""The 2-rank job ``test_train_ddp.py`` launches with ``torchrun --nproc_per_node 2`` (CPU, gloo).

Every rank trains through the real ``training.loop.train`` and saves, per run tag, what it ended with: its model's
parameters and buffers, the dataset indices it read and the world size. The test compares the ranks with each
other and with a one-process run.

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/ddp_job.py OUT
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

import metricnet_data.training.loop as loop
from metricnet_data.training.recipe import resolve_config
from toy_data import ToyPolicyDataset, ToyScaleDataset

SCALE_MODEL = {"image_size": 32, "depth": {"pretrain_image_size": 32}}
POLICY_MODEL = {"num_layers": 1, "encoding": 32, "depth_image_size": 32}
B = 4  # the batch of one rank; the global batch is 2 x B


class Logged(torch.utils.data.Dataset):
    """A dataset that remembers which indices this rank read."""

    def __init__(self, ds):
        self.ds, self.seen = ds, []

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        self.seen.append(int(i))
        return self.ds[i]

    def __getattr__(self, name):  # phis, action_stats, ... of the wrapped dataset
        if name in ("ds", "seen"):
            raise AttributeError(name)
        return getattr(self.ds, name)


# the cached Lite0 maps of a 128x96 frame in the CPU recipes: MetricNet reads the trunk, the policies stride 16
FEATURES = {"scalenet": (320, 3, 4), "policy": (112, 6, 8)}


def datasets(kind: str, n: int):
    f = FEATURES["scalenet" if kind.startswith("scalenet") else "policy"] if kind.endswith("-features") else None
    if kind.startswith("scalenet"):
        return Logged(ToyScaleDataset(n, 32, seed=0, features=f)), None
    return Logged(ToyPolicyDataset(n, 32, seed=0, features=f)), None


def model_kind(kind: str) -> str:
    return kind.split("-")[0]


def config(kind: str, **train):
    base = {"batch_size": 2 * B, "epochs": 1, "deterministic": True, "workers": 0}
    if kind.endswith("-features"):  # the CPU recipes: cached, frozen Lite0 features, trained 1x1 head / reductions
        return resolve_config(model_kind(kind), f"{model_kind(kind)}-cpu", {"train": dict(base, **train)})
    model = SCALE_MODEL if kind == "scalenet" else POLICY_MODEL
    return resolve_config(kind, f"{kind}-tiny", {"model": model, "train": dict(base, **train)})


def run(out: Path, tag: str, kind: str, n: int, resume: bool = False, stop_at: int | None = None,
        slow_save: float = 0.0, **train):
    made = []
    build = loop.build_model
    write = loop.ckpt.save_checkpoint

    def slow_write(*a, **k):  # rank 0 writes slowly: the other rank must not run ahead of the checkpoint on disk
        import time

        time.sleep(slow_save)
        return write(*a, **k)

    if slow_save:
        loop.ckpt.save_checkpoint = slow_write

    def capture(*a, **k):  # the rank's own model object, to save its weights after training
        made.append(build(*a, **k))
        return made[-1]

    loop.build_model = capture
    data = datasets(kind, n)

    def on_step(step):
        if stop_at is not None and step == stop_at:
            raise loop.Interrupted()

    try:
        loop.train(model_kind(kind), [], out / tag / "run", config(kind, **train), datasets=data, resume=resume,
                   on_step=on_step, say=lambda m: None)
    except loop.Interrupted:
        pass
    finally:
        loop.build_model = build
        loop.ckpt.save_checkpoint = write
    import torch.distributed as tdist

    rank = tdist.get_rank()
    state = {k: v.detach().clone() for k, v in made[-1].state_dict().items()}
    grads = {k: p.grad.clone() for k, p in made[-1].named_parameters() if p.grad is not None}  # the last step's
    torch.save({"state": state, "grads": grads, "seen": data[0].seen, "world": tdist.get_world_size()},
               out / f"{tag}-rank{rank}.pt")


def main(out: Path) -> None:
    assert int(os.environ["WORLD_SIZE"]) == 2, "launch with torchrun --nproc_per_node 2"
    torch.set_num_threads(1)
    # one step, global batch 2B = the whole training set: compared with one process, batch 2B
    run(out, "step-scalenet", "scalenet", 2 * B)
    # a few steps of every recipe: the ranks must stay identical
    for kind in ("scalenet", "nomad", "flownav", "scalenet-features", "nomad-features", "flownav-features"):
        run(out, f"few-{kind}", kind, 6 * B)
    # resume under torchrun: stopped after step 3 (checkpoint every step), resumed, vs not stopped
    run(out, "whole-nomad", "nomad", 4 * B, epochs=2, checkpoint_every_steps=1)
    # rank 0 takes 2 s to write each checkpoint: stopped at step 3, the resume right after must find step 3 on
    # every rank (otherwise rank 1 can resume from step 2 while rank 0 still writes step 3, and the job hangs)
    run(out, "cut-nomad", "nomad", 4 * B, epochs=2, checkpoint_every_steps=1, stop_at=3, slow_save=2.0)
    run(out, "cut-nomad", "nomad", 4 * B, epochs=2, checkpoint_every_steps=1, resume=True)
    import torch.distributed as tdist

    tdist.destroy_process_group()


if __name__ == "__main__":
    main(Path(sys.argv[1]))
