"""The run folder and its checkpoints.

::

    RUN/
      config.yaml                 the resolved recipe (file + --set + command-line options)
      metrics.jsonl               one JSON line per epoch: test-split metrics (and the train loss)
      tb/                         TensorBoard event files
      last                        text pointer to the newest complete checkpoint, e.g. "checkpoints/step-00000120"
      checkpoints/step-NNNNNNNN/
        model.safetensors         weights (the model being trained)
        ema.safetensors           EMA weights (policies)
        released_unused.safetensors  (imported NoMaD only) the file's tensors the model does not hold, kept so
                                  that `export nomad` writes them back unchanged
        state.pt                  optimizer, scheduler, RNG states, epoch/step, data-order seed (torch.save;
                                  read back with torch.load(weights_only=True))
        meta.json                 kind, model config, normalisation stats, label definition, preprocessing,
                                  weight-file provenance, progress

A checkpoint folder is written under a temporary name and renamed, then ``last`` is replaced atomically: a crash
leaves the previous checkpoint as ``last``.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field, fields
from pathlib import Path

import torch
from safetensors.torch import save_file

from ...store.layout import atomic_write_bytes, fsync_dir

CHECKPOINTS = "checkpoints"
LAST = "last"


class CheckpointError(ValueError):
    """A run folder without a usable checkpoint (names the folder and the fix)."""


def _contiguous_cpu(state: dict) -> dict:
    return {k: v.detach().to("cpu").contiguous() for k, v in state.items()}


def save_checkpoint(
    run: Path,
    step: int,
    weights: dict[str, torch.Tensor],
    meta: "CheckpointMeta | dict",
    state: dict,
    ema_weights: dict[str, torch.Tensor] | None = None,
    keep: int = 3,
    extra: dict[str, dict[str, torch.Tensor]] | None = None,
) -> Path:
    """Write checkpoint ``step`` of ``run`` atomically and point ``last`` at it. ``extra``: more safetensors
    files of the checkpoint (file name -> tensors), e.g. the tensors of an imported file that the model does
    not hold (``released_unused.safetensors``)."""
    run = Path(run)
    root = run / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:08d}"
    final = root / name
    tmp = root / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    if not isinstance(meta, CheckpointMeta):
        meta = CheckpointMeta.from_dict(meta, str(final / "meta.json"))
    meta = meta.to_dict()
    meta_json = json.dumps(meta, sort_keys=True, default=str)
    save_file(_contiguous_cpu(weights), str(tmp / "model.safetensors"), metadata={"meta": meta_json})
    if ema_weights is not None:
        save_file(_contiguous_cpu(ema_weights), str(tmp / "ema.safetensors"), metadata={"meta": meta_json})
    for fname, tensors in (extra or {}).items():
        if "/" in fname or not fname.endswith(".safetensors") or fname in ("model.safetensors", "ema.safetensors"):
            raise ValueError(f"extra checkpoint file {fname!r}: a plain *.safetensors name other than the weights")
        save_file(_contiguous_cpu(tensors), str(tmp / fname))
    torch.save(state, str(tmp / "state.pt"))
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True, default=str))
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    fsync_dir(root)
    atomic_write_bytes(run / LAST, f"{CHECKPOINTS}/{name}\n".encode())
    _prune(root, keep, final)
    return final


def _prune(root: Path, keep: int, newest: Path) -> None:
    if keep <= 0:
        return
    done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step-"))
    for p in done[:-keep]:
        if p != newest:
            shutil.rmtree(p, ignore_errors=True)


def latest_checkpoint(run: str | Path) -> Path:
    run = Path(run)
    if (run / "model.safetensors").is_file() and (run / "meta.json").is_file():
        return run  # a checkpoint folder itself
    ptr = run / LAST
    if not ptr.is_file():
        raise CheckpointError(
            f"{run}: no checkpoint (missing {ptr}); pass a run folder written by `metricnet-data train`, "
            "or train first"
        )
    try:
        target = ptr.read_bytes().decode("utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{ptr}: unreadable ({e}); the run is damaged") from None
    base = (run / CHECKPOINTS).resolve()
    try:
        folder = (run / target).resolve()
    except (OSError, RuntimeError) as e:
        raise CheckpointError(f"{ptr} points at {target!r}, which cannot be resolved ({e})") from None
    if Path(target).is_absolute() or base not in folder.parents:
        raise CheckpointError(f"{ptr} points at {target!r}, outside {run / CHECKPOINTS}; refused (a run's `last` "
                              f"names one of its own checkpoints, e.g. checkpoints/step-00000120)")
    if not (folder / "model.safetensors").is_file():
        raise CheckpointError(f"{ptr} points at {folder}, which has no model.safetensors; the run is damaged")
    return folder


OLD_PREPROCESS_MODULE = "metricnet_data.training.preprocess."
"""Where checkpoints written before the preprocessing functions lived in ``models`` name them; read as
``metricnet_data.models.preprocess.``."""
PREPROCESS_MODULE = "metricnet_data.models.preprocess."

_TRAINED = ("recipe", "datasets", "labels", "observations")  # a trained run's sections (absent in imported ones)
_PROGRESS = ("train_mean_phi", "constant_phi", "last_metrics")  # written with every trained checkpoint, even null


@dataclass
class CheckpointMeta:
    """A checkpoint's ``meta.json``: the kind and model config, the recipe, the data it saw, its preprocessing,
    the provenance of its weights and its progress. Written by the training loop and the importers, read by the
    handles, fine-tuning, resume and the scale evaluation. ``extra`` holds the keys an importer records on top
    (``imported``, ``architecture``, the released policies' label records, ...)."""

    kind: str
    model: dict
    preprocessing: dict
    weights: dict = field(default_factory=dict)
    format: int = 1
    step: int = 0
    epoch: int = 0
    recipe: dict | None = None
    datasets: list | None = None
    labels: dict | None = None
    observations: dict | None = None
    features: dict | None = None
    action_normalisation: dict | None = None
    train_mean_phi: float | None = None
    constant_phi: float | None = None
    last_metrics: dict | None = None
    extra: dict = field(default_factory=dict)

    @property
    def trained(self) -> bool:
        """Written by the training loop (an imported or untrained run folder has no recipe)."""
        return self.recipe is not None

    @property
    def imported(self) -> bool:
        return bool(self.extra.get("imported"))

    @property
    def architecture(self) -> str | None:
        return self.extra.get("architecture")

    @property
    def preprocess_function(self) -> str:
        return str(self.preprocessing.get("function", ""))

    def to_dict(self) -> dict:
        """The JSON object ``meta.json`` holds (the keys as the loop and the importers have always written them)."""
        d = {"format": self.format, "kind": self.kind, "model": self.model}
        for k in _TRAINED:
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        d.update(preprocessing=self.preprocessing, weights=self.weights)
        for k in ("features", "action_normalisation"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        d.update(self.extra)
        d.update(step=self.step, epoch=self.epoch)
        if self.trained:
            d.update({k: getattr(self, k) for k in _PROGRESS})
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "meta.json") -> "CheckpointMeta":
        """A meta.json object, checked for the fields every reader relies on; ``CheckpointError`` naming ``where``.
        The preprocessing function's former module path is read as its home in ``models.preprocess``."""
        for k, typ in (("kind", str), ("model", dict)):
            if not isinstance(d.get(k), typ):
                raise CheckpointError(f"{where}: {k} must be a {typ.__name__}, got {type(d.get(k)).__name__}; "
                                      "the checkpoint is damaged or from another tool")
        pre = d.get("preprocessing")
        pre = dict(pre) if isinstance(pre, dict) else {}
        fn = pre.get("function")
        if isinstance(fn, str) and fn.startswith(OLD_PREPROCESS_MODULE):
            pre["function"] = PREPROCESS_MODULE + fn[len(OLD_PREPROCESS_MODULE):]
        known = {f.name for f in fields(cls)} - {"extra"}
        kw = {k: v for k, v in d.items() if k in known}
        kw["preprocessing"] = pre
        if not isinstance(kw.get("weights", {}), dict):
            kw["weights"] = {}
        return cls(**kw, extra={k: v for k, v in d.items() if k not in known})


def read_meta(folder: Path) -> CheckpointMeta:
    p = Path(folder) / "meta.json"
    from ...core.untrusted import UntrustedInputError, json_file

    try:
        meta = json_file(p, what="checkpoint meta.json", mapping=False)
    except UntrustedInputError as e:
        raise CheckpointError(str(e)) from None
    except FileNotFoundError:
        raise CheckpointError(f"{p}: missing; not a checkpoint written by `metricnet-data train`") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{p}: not valid JSON ({e}); the checkpoint is damaged") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{p}: holds a JSON {type(meta).__name__}, expected an object; the checkpoint is damaged")
    return CheckpointMeta.from_dict(meta, str(p))


def tensor_shapes(f: Path) -> dict[str, tuple[int, ...]]:
    """Names and shapes in a safetensors file, from its header only (nothing is loaded)."""
    from ...core.untrusted import UntrustedInputError, safetensors_shapes

    try:
        return safetensors_shapes(f)
    except FileNotFoundError:
        raise CheckpointError(f"{f}: missing; the checkpoint is incomplete") from None
    except UntrustedInputError as e:
        raise CheckpointError(f"{e}; the checkpoint is damaged or was not written by `metricnet-data train`"
                              ) from None


def weights_file(folder: Path, ema: bool = False) -> Path:
    folder = Path(folder)
    f = folder / ("ema.safetensors" if ema else "model.safetensors")
    if ema and not f.is_file():
        f = folder / "model.safetensors"
    return f


def read_weights(folder: Path, ema: bool = False) -> dict[str, torch.Tensor]:
    f = weights_file(folder, ema)
    from ...core.untrusted import UntrustedInputError, safetensors_load

    tensor_shapes(f)  # a clear error for a damaged header
    try:
        return safetensors_load(f)
    except UntrustedInputError as e:
        raise CheckpointError(f"{e}; the checkpoint is damaged") from None


def read_state(folder: Path) -> dict:
    import pickle

    p = Path(folder) / "state.pt"
    if not p.is_file():
        raise CheckpointError(f"{p}: missing; the checkpoint is incomplete")
    from ...core.untrusted import plain, torch_load

    try:
        state = torch_load(p, what="checkpoint state")
    except (pickle.UnpicklingError, EOFError, RuntimeError, ValueError, TypeError, AttributeError, KeyError,
            OSError, ImportError) as e:
        raise CheckpointError(f"{plain(e, 300)}: not a valid checkpoint state (empty, truncated, or holding objects "
                              f"other than tensors and plain values; it was not run). Resume from another checkpoint "
                              f"or train again") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{p}: not a valid checkpoint state (a {type(state).__name__}, expected a mapping)")
    if state.get("imported"):
        return state
    missing = [k for k, t in STATE_KEYS.items() if not isinstance(state.get(k), t) or isinstance(state.get(k), bool)]
    if missing:
        raise CheckpointError(f"{p}: not a valid checkpoint state ({', '.join(missing)} missing or of the wrong "
                              f"type); resume from another checkpoint or train again")
    return state


# what a training state.pt holds (and its type), checked before a resume uses any of it
STATE_KEYS = {"optimizer": dict, "scheduler": dict, "step": int, "epoch": int, "batch_in_epoch": int,
              "phi_sum": (int, float), "phi_count": int, "metrics_lines": int, "data_seed": int,
              "steps_per_epoch": int}
