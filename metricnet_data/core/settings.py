"""One schema for every setting a user or a file can give: recipe sections, model configurations (from a recipe,
``--set``, a checkpoint's meta or an ``--original-config`` file), pipeline labels and command-line counts.

A section is checked against its defaults: each value must have the type its default has (a whole number where
the default is one, a finite real where it is a float, true/false, text, a list of the same), unknown keys are
refused with a did-you-mean, and every size and count has an upper bound that fits one machine (:data:`BOUNDS`,
looked up by the key's last name). ``ValueError`` names the key and, when given, the file it came from.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers

# (lo, hi) of every size and count by key name: what a model, a recipe or a pipeline may ask for
BOUNDS: dict[str, tuple[float, float]] = {
    # model widths, depths and sizes
    "image_size": (16, 1024), "depth_image_size": (16, 1024), "pretrain_image_size": (16, 4096),
    "horizon": (1, 256), "len_traj_pred": (1, 256), "context": (1, 64), "context_size": (0, 64),
    "d_model": (1, 8192), "encoding": (1, 8192), "encoding_size": (1, 8192), "hidden_size": (1, 8192),
    "ff_dim": (1, 65536), "ff_mult": (1, 64), "mha_ff_dim_factor": (1, 64), "mlp_ratio": (1, 64),
    "num_layers": (1, 64), "num_hidden_layers": (1, 64), "mha_num_attention_layers": (1, 64),
    "num_heads": (1, 128), "num_attention_heads": (1, 128), "mha_num_attention_heads": (1, 128),
    "down_dims": (1, 8192), "width_coefficient": (0.05, 8), "depth_coefficient": (0.05, 8),
    "time_embed_dim": (1, 8192), "unet_kernel": (1, 31), "unet_groups": (1, 1024),
    "num_steps": (1, 1000), "num_diffusion_iters": (1, 1000), "noise_draws": (1, 64), "patch_size": (1, 256),
    "max_goal_dist": (0, 10_000), "min_dist_cat": (0, 10_000), "max_dist_cat": (0, 10_000),
    # training
    "epochs": (1, 100_000), "batch_size": (1, 1 << 20), "eval_batch_size": (1, 1 << 20),
    "eval_max_batches": (1, 1 << 31), "checkpoint_every_steps": (0, 1 << 40), "keep_checkpoints": (0, 100_000),
    "log_every_steps": (0, 1 << 40), "workers": (0, 1024), "seed": (0, 2 ** 32 - 1), "warmup_epochs": (0, 100_000),
    "lr": (0, 10), "weight_decay": (0, 100), "min_lr_ratio": (0, 1), "grad_clip": (0, 1e9),
    "waypoint_noise": (0, 100), "dropout": (0, 1), "pool_dropout": (0, 1), "goal_mask_prob": (0, 1),
    "ema_power": (0, 10), "ema_max_decay": (0, 1),
    # labels of a pipeline, commands' counts
    "strides": (1, 10_000), "min_phi": (0, 1e6), "test_fraction": (0, 1), "sources_per_shard": (1, 1_000_000),
    "seeds": (1, 100_000), "episodes": (1, 10_000_000),
}
MAX_INT = 2 ** 63 - 1
MAX_LIST = 4096  # items of one list-valued setting


def _where(key: str, file) -> str:
    return f"{file}: {key}" if file else key


def _num(x) -> str:
    return f"{int(x):,}" if float(x).is_integer() else f"{x:g}"


def check_number(key: str, v, *, integer: bool, file=None, bounds: dict | None = None):
    """``v`` as a finite real (or a whole number with ``integer``) within the bound of ``key``'s last name."""
    b = (bounds or BOUNDS).get(key.rsplit(".", 1)[-1])
    kind = "a whole number" if integer else "a finite number"
    ok = isinstance(v, numbers.Real) and not isinstance(v, bool)
    if ok and integer:
        ok = isinstance(v, numbers.Integral) and abs(int(v)) <= MAX_INT
    if ok and not integer:
        try:
            ok = math.isfinite(float(v))
        except OverflowError:
            ok = False
    if ok and b is not None:
        ok = b[0] <= v <= b[1]
    if not ok:
        rng = f", at least {_num(b[0])} and at most {_num(b[1])}" if b is not None else ""
        shown = repr(v)
        more = "..." if len(shown) > 60 else ""
        raise ValueError(f"{_where(key, file)} must be {kind}{rng} (got {shown[:60]}{more})")
    return int(v) if integer else float(v)


def check_like(key: str, v, default, *, file=None, bounds: dict | None = None):
    """``v`` checked to have the type of ``default`` (see the module docstring); returns it (numbers normalised)."""
    if v is None:
        return None
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise ValueError(f"{_where(key, file)} must be true or false (got {repr(v)[:60]})")
        return v
    if isinstance(default, numbers.Integral):
        return check_number(key, v, integer=True, file=file, bounds=bounds)
    if isinstance(default, numbers.Real):
        return check_number(key, v, integer=False, file=file, bounds=bounds)
    if isinstance(default, str):
        if not isinstance(v, str) or len(v) > 4096:
            raise ValueError(f"{_where(key, file)} must be text (got {repr(v)[:60]})")
        return v
    if isinstance(default, (list, tuple)):
        if not isinstance(v, (list, tuple)) or len(v) > MAX_LIST:
            raise ValueError(f"{_where(key, file)} must be a list of at most {MAX_LIST} values (got {repr(v)[:60]})")
        if default:
            return [check_like(key, x, default[0], file=file, bounds=bounds) for x in v]
        return list(v)
    if isinstance(default, dict):
        if not isinstance(v, dict):
            raise ValueError(f"{_where(key, file)} must be a mapping (got {repr(v)[:60]})")
        return check_section(v, default, key, file=file, bounds=bounds, open_ended=not default)
    if dataclasses.is_dataclass(default):
        if not isinstance(v, dict):
            raise ValueError(f"{_where(key, file)} must be a mapping (got {repr(v)[:60]})")
        return check_section(v, defaults_of(default), key, file=file, bounds=bounds)
    return check_free(key, v, file=file, bounds=bounds)


def check_free(key: str, v, *, file=None, bounds: dict | None = None, depth: int = 0):
    """A value with no typed default (``None``, a free-form map): numbers finite and within their bounds."""
    if depth > 32:
        raise ValueError(f"{_where(key, file)} is nested too deeply")
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, numbers.Real):
        return check_number(key, v, integer=isinstance(v, numbers.Integral), file=file, bounds=bounds)
    if isinstance(v, (list, tuple)):
        if len(v) > MAX_LIST:
            raise ValueError(f"{_where(key, file)} holds {len(v)} values, more than {MAX_LIST}")
        return [check_free(key, x, file=file, bounds=bounds, depth=depth + 1) for x in v]
    if isinstance(v, dict):
        return {k: check_free(f"{key}.{k}", x, file=file, bounds=bounds, depth=depth + 1) for k, x in v.items()}
    raise ValueError(f"{_where(key, file)}: {type(v).__name__} is not a setting value")


def defaults_of(cls_or_obj) -> dict:
    """The defaults of a dataclass's fields, by name (a field without one maps to None: any checked value)."""
    out = {}
    for f in dataclasses.fields(cls_or_obj):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            out[f.name] = f.default_factory()  # type: ignore[misc]
        else:
            out[f.name] = None
    return out


def check_section(d, defaults: dict, name: str, *, file=None, bounds: dict | None = None, open_ended: bool = False,
                  extra: dict | None = None) -> dict:
    """A mapping whose keys are those of ``defaults`` (and ``extra``), each value :func:`check_like` its default;
    ``open_ended`` accepts other keys (checked by :func:`check_free`). Returns a checked copy."""
    if not isinstance(d, dict):
        raise ValueError(f"{_where(name, file)} must be a mapping (got {repr(d)[:60]})")
    known = {**defaults, **(extra or {})}
    out = {}
    for k, v in d.items():
        key = f"{name}.{k}" if name else str(k)
        if not isinstance(k, str):
            raise ValueError(f"{_where(name or 'settings', file)}: key {repr(k)[:40]} is not text")
        if k not in known:
            if open_ended:
                out[k] = check_free(key, v, file=file, bounds=bounds)
                continue
            close = difflib.get_close_matches(k, sorted(known), n=1, cutoff=0.6)
            raise ValueError(f"{_where(key, file)}: unknown setting" + (f" (did you mean {close[0]!r}?)" if close
                                                                        else f" (known: {', '.join(sorted(known))})"))
        out[k] = check_like(key, v, known[k], file=file, bounds=bounds)
    return out
