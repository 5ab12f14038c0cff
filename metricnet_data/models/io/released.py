"""The authors' released checkpoints as run folders: NoMaD's ``nomad.pth``, MetricNet's ``latest.pth`` and FlowNav.

``import_nomad`` / ``import_metricnet`` / ``import_flownav(file, out)`` check that the file is the zip container
``torch.save`` writes (uncompressed records, no bigger than the file: no zip bombs), read it with
``torch.load(weights_only=True)`` (a file that needs more than tensors is refused), map every tensor explicitly onto our module names, and writes a normal run folder
(``checkpoints/step-00000000`` with safetensors weights and a ``meta.json`` carrying the original's action
normalisation, label definition and preprocessing, the file's sha256 and the source repository). Strict: a
tensor of the file that no rule maps, a mapped tensor our model lacks or holds in another shape, and a tensor of
our model the file does not provide are all errors that name the tensor. The few tensors the original's own
forward never reads are dropped by name, with the reason recorded in ``meta.json``.

* NoMaD (robodhruv/visualnav-transformer): our ``NoMaD`` holds the same parameters under other names; the
  import is a rename table (below). ``vision_encoder.positional_encoding.pos_enc`` is the fixed sinusoidal table
  our encoder computes itself; it is compared with it and also gives the context size.
  ``vision_encoder.sa_layer.*`` is the template layer handed to ``nn.TransformerEncoder`` (which deep-copies it);
  the forward never calls it, so it carries no trained values and is dropped.
* MetricNet (utn-air/metricnet): its architecture differs from our ``MetricNet`` (convolutional residual
  projection of the image features, residual MLP blocks with BatchNorm on the depth tokens, tanh-GELU), so the
  import builds :class:`ReleasedMetricNet` (``released_metricnet.py``), the released architecture under the
  original's parameter names: the key map strips torch.compile's ``_orig_mod.`` prefix and maps
  Depth-Anything-V2's DINOv2 names onto transformers' ``Dinov2Model`` (qkv split into q/k/v,
  :func:`weights.map_depth_anything_keys`).
* FlowNav (utn-air/flownav, as the MetricNet benchmark loads it: NoMaD_ViNT with a depth encoder): NoMaD's
  rename table for the shared parts, Depth-Anything-V2's DINOv2 names for ``vision_encoder.depth_encoder.*``
  (as for MetricNet), and ``vision_encoder.compress_depth_enc.2`` (the Linear after AdaptiveAvgPool1d and
  Flatten) onto ``depth_proj.2``. The run folder is our FlowNav with ``depth_branch: nomad_vint``
  (models/flownav.py): DINOv2 layer-11 tokens of the frame zero-padded 96 -> 98, pooled to 64, the token order
  [obs, depth, goal] and NoMaD_ViNT's goal-masked average; flow time passed to the U-Net as t itself, and 9
  Euler steps (the benchmark integrates over ``torch.linspace(0, 1, 10)``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch
from torch import nn

from ...core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from ..kinds import kind_of
from ..metricnet.released_arch import RELEASED_METRICNET, ReleasedMetricNet
from .weights import WeightsError, map_depth_anything_keys, sha256_of


NOMAD_SOURCE = {
    "repository": "https://github.com/robodhruv/visualnav-transformer",
    "commit": "dca79815b704e5aa9c6bdc3082351f9e3b2848c2",
    "config": "train/config/nomad.yaml, train/vint_train/data/data_config.yaml",
    "published": "nomad.pth in the README's 'Pre-Trained Models' Google Drive folder "
                 "https://drive.google.com/drive/folders/1a9yWR2iooXFAqjQHetz263--4_2FFggg",
}
METRICNET_SOURCE = {
    "repository": "https://github.com/utn-air/metricnet",
    "commit": "6feb0a726964e89e1677af23539f668cc736d4b1",
    "config": "metricnet/config/metricnet.yaml (embedding_size 384, n_conv_res_blocks 1, n_lin_res_blocks 3)",
    "published": "latest.pth in https://github.com/utn-air/metricnet/releases (v1.0.0)",
}

# The released NoMaD's configuration (train/config/nomad.yaml and data_config.yaml at NOMAD_SOURCE's commit),
# in the original's own key names; --original-config FILE replaces any of them.
NOMAD_ORIGINAL_CONFIG = {
    "context_size": 3,
    "encoding_size": 256,
    "mha_num_attention_heads": 4,
    "mha_num_attention_layers": 4,
    "mha_ff_dim_factor": 4,
    "down_dims": [64, 128, 256],
    "cond_predict_scale": False,
    "num_diffusion_iters": 10,
    "len_traj_pred": 8,
    "image_size": [96, 96],
    "goal_mask_prob": 0.5,
    "alpha": 1e-4,
    "distance": {"min_dist_cat": 0, "max_dist_cat": 20},
    "action": {"min_dist_cat": 3, "max_dist_cat": 20},
    "action_stats": {"min": list(NOMAD_DELTA_MIN), "max": list(NOMAD_DELTA_MAX)},
    "obs_encoder": "efficientnet-b0",
}


FLOWNAV_SOURCE = {
    "repository": "https://github.com/utn-air/metricnet",
    "commit": "6feb0a726964e89e1677af23539f668cc736d4b1",
    "config": "metricnet/config/flownav.yaml; the model built by metricnet/benchmark/models_utils.py load_model "
              "(metricnet/models/nomad/nomad_vint.py NoMaD_ViNT with depth.include_depth_encoding), sampled by "
              "metricnet/benchmark/evaluator_utils.py (torchdiffeq Euler over linspace(0, 1, 10))",
    "training": "https://github.com/utn-air/flownav (flownav/config/flownav.yaml, flownav/training/train.py)",
    "published": "FlowNav checkpoints of https://github.com/utn-air/flownav releases",
}

# metricnet/config/flownav.yaml at FLOWNAV_SOURCE's commit (the NoMaD keys in the original's names) plus the depth
# block; the action statistics are metricnet/data/data_config.yaml's.
FLOWNAV_ORIGINAL_CONFIG = dict(
    NOMAD_ORIGINAL_CONFIG,
    depth={"include_depth_encoding": True, "depth_encoder": "vits", "dino_layer_idx": {"vits": [2, 5, 8, 11]},
           "pool_dim": 64, "out_dim": {"vits": 384}},
    ode_time_points=10,  # evaluator_utils.py: torchdiffeq.odeint(..., torch.linspace(0, 1, k_steps=10), method="euler")
)


class ReleasedLayoutError(WeightsError):
    """A checkpoint that does not have the released layout (names the file, the tensor and the fix)."""


# ----------------------------------------------------------------------------------------------- reading
MAX_CHECKPOINT_BYTES = 8 << 30  # the released files are 0.1-0.2 GB; nothing here is bigger


def check_torch_zip(path: Path) -> None:
    """Refuse anything but the zip container ``torch.save`` writes, before torch reads a byte of it.

    torch.save stores every record uncompressed (ZIP_STORED), so a record's size is its size on disk and
    reading the file takes no more memory than the file holds: a compressed record (a zip bomb), a record
    bigger than the file, links, the pre-1.6 pickle container (not a zip at all) and files over
    ``MAX_CHECKPOINT_BYTES`` are refused with the reason.
    """
    import zipfile

    if path.is_symlink():
        raise ReleasedLayoutError(f"{path}: is a symbolic link; pass the checkpoint file itself")
    size = path.stat().st_size
    if size > MAX_CHECKPOINT_BYTES:
        raise ReleasedLayoutError(f"{path}: {size} bytes, over the {MAX_CHECKPOINT_BYTES} a released checkpoint can "
                                  "be; refused")
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise ReleasedLayoutError(
            f"{path}: not the zip container torch.save writes ({type(e).__name__}: {e}); the released files are "
            "torch.save zip archives. Fix: pass the authors' file, or re-save it with torch.save(state_dict, FILE) "
            "(torch >= 1.6)") from None
    if not infos:
        raise ReleasedLayoutError(f"{path}: an empty zip archive, not a torch.save checkpoint")
    for info in infos:
        if info.compress_type != zipfile.ZIP_STORED:
            raise ReleasedLayoutError(
                f"{path}: record {info.filename!r} is compressed (method {info.compress_type}); torch.save stores "
                "every record uncompressed, so this file was not written by it (a compressed record can expand "
                "far beyond the file: refused)")
        if info.file_size > size or info.file_size != info.compress_size:
            raise ReleasedLayoutError(f"{path}: record {info.filename!r} declares {info.file_size} bytes in a "
                                      f"{size}-byte file; the archive is damaged or crafted")


def read_released(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """(state dict, sha256) of a released ``.pth``, loaded with ``weights_only=True``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    check_torch_zip(path)
    digest = sha256_of(path)
    from ...core.untrusted import UntrustedInputError, torch_load

    try:
        obj = torch_load(path, what="released checkpoint")
    except UntrustedInputError as e:
        raise ReleasedLayoutError(
            f"refused: {e}. The released files are plain state dicts of tensors (read with weights_only=True); "
            "a file that needs arbitrary "
            "Python objects to load is not imported. Fix: pass the authors' nomad.pth / latest.pth, or re-save "
            "your model with torch.save(model.state_dict(), FILE)") from None
    if not isinstance(obj, dict):
        raise ReleasedLayoutError(f"{path}: holds a {type(obj).__name__}, not a state dict of tensors; pass the "
                           "state-dict file (torch.save(model.state_dict(), FILE))")
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise ReleasedLayoutError(f"{path}: not a plain state dict: entries {bad[:5]} are not tensors (a training "
                           "checkpoint with optimizer state?); pass the weights-only file")
    return dict(obj), digest


# ----------------------------------------------------------------------------------------------- strict mapping
def _apply_rules(key: str, rules: list[tuple[re.Pattern, str]]) -> str | None:
    for pat, rep in rules:
        if pat.match(key):
            return pat.sub(rep, key)
    return None


def strict_fill(model: nn.Module, mapped: dict[str, torch.Tensor], path: Path, what: str,
                provided_elsewhere: tuple[str, ...] = (), origin: dict[str, str] | None = None) -> dict[str, torch.Tensor]:
    """Our state dict with every entry taken from ``mapped`` (names/shapes checked); errors name the tensors.

    ``origin`` maps our names back to the file's, so a message names the tensor as the file spells it.
    """
    own = model.state_dict()
    origin = origin or {}
    problems = []
    for ours, v in mapped.items():
        name = f"{origin[ours]} (-> {ours})" if ours in origin and origin[ours] != ours else ours
        if ours not in own:
            problems.append(f"{name}: no such tensor in our {what}")
        elif tuple(v.shape) != tuple(own[ours].shape):
            problems.append(f"{name}: file shape {tuple(v.shape)}, the released layout has {tuple(own[ours].shape)}")
        elif v.is_floating_point() != own[ours].is_floating_point():
            problems.append(f"{name}: file dtype {v.dtype}, the released layout has {own[ours].dtype}")
        elif v.is_floating_point() and not bool(torch.isfinite(v).all()):
            problems.append(f"{name}: holds NaN or infinite values")
    inverse_missing = [k for k in own if k not in mapped and not k.startswith(provided_elsewhere)]
    missing = [origin.get(k, k) for k in inverse_missing]
    if problems or missing:
        parts = []
        if problems:
            parts.append("tensors that do not fit: " + "; ".join(problems[:8]) + (" ..." if len(problems) > 8 else ""))
        if missing:
            parts.append(f"{len(missing)} tensors the file does not provide: {', '.join(missing[:8])}"
                         + (" ..." if len(missing) > 8 else ""))
        raise ReleasedLayoutError(f"{path}: does not have the released {what} layout: " + "; ".join(parts)
                           + ". Fix: pass the unmodified released file, or --original-config with the settings "
                             "the file was trained with")
    out = {}
    for k, v in own.items():
        if k not in mapped and v.is_meta:
            raise ReleasedLayoutError(f"{path}: {k} has no value (internal: a model built on the meta device needs "
                                      "every tensor from the file)")
        out[k] = mapped[k].to(v.dtype).clone() if k in mapped else v.clone()
    return out


def _unmapped_error(path: Path, keys: list[str], what: str) -> ReleasedLayoutError:
    return ReleasedLayoutError(
        f"{path}: {len(keys)} tensors that are not part of the released {what} layout: {', '.join(sorted(keys)[:8])}"
        + (" ..." if len(keys) > 8 else "")
        + ". Every tensor must map onto the model (nothing is dropped silently). Fix: pass the authors' released "
          f"{what} file, or a state dict saved from their {what} class without renamed or extra tensors"
    )


# ----------------------------------------------------------------------------------------------- NoMaD
_RES_PARTS = [
    (r"blocks\.0\.block\.0\.", "block1.conv."),
    (r"blocks\.0\.block\.1\.", "block1.norm."),
    (r"blocks\.1\.block\.0\.", "block2.conv."),
    (r"blocks\.1\.block\.1\.", "block2.norm."),
    (r"cond_encoder\.1\.", "film.1."),
    (r"residual_conv\.", "skip."),
]


def _nomad_rules() -> list[tuple[re.Pattern, str]]:
    r = [
        (r"^vision_encoder\.(obs_encoder|goal_encoder)\.(.+)$", r"encoder.\1.\2"),
        (r"^vision_encoder\.compress_obs_enc\.(weight|bias)$", r"encoder.obs_proj.\1"),
        (r"^vision_encoder\.compress_goal_enc\.(weight|bias)$", r"encoder.goal_proj.\1"),
        (r"^vision_encoder\.sa_encoder\.layers\.(\d+)\.(.+)$", r"encoder.transformer.layers.\1.\2"),
        (r"^noise_pred_net\.diffusion_step_encoder\.1\.(weight|bias)$", r"noise_net.time_mlp.0.\1"),
        (r"^noise_pred_net\.diffusion_step_encoder\.3\.(weight|bias)$", r"noise_net.time_mlp.2.\1"),
        (r"^noise_pred_net\.(down|up)_modules\.(\d+)\.2\.conv\.(weight|bias)$", r"noise_net.\1.\2.2.\3"),
        (r"^noise_pred_net\.final_conv\.0\.block\.0\.(weight|bias)$", r"noise_net.final.0.conv.\1"),
        (r"^noise_pred_net\.final_conv\.0\.block\.1\.(weight|bias)$", r"noise_net.final.0.norm.\1"),
        (r"^noise_pred_net\.final_conv\.1\.(weight|bias)$", r"noise_net.final.1.\1"),
        (r"^dist_pred_net\.network\.(0|2|4)\.(weight|bias)$", r"dist_head.\1.\2"),
    ]
    for part, ours in _RES_PARTS:
        r.append((rf"^noise_pred_net\.(down|up)_modules\.(\d+)\.([01])\.{part}(weight|bias)$",
                  rf"noise_net.\1.\2.\3.{ours}\4"))
        r.append((rf"^noise_pred_net\.mid_modules\.([01])\.{part}(weight|bias)$", rf"noise_net.mid.\1.{ours}\2"))
    return [(re.compile(p), s) for p, s in r]


def _nomad_expected_names(model, rules) -> dict[str, str]:
    """Our name -> the released file's name, for every tensor the rules can produce (to name missing ones)."""
    from_manifest = {}
    for ours in model.state_dict():
        for theirs in _nomad_candidates(ours):
            if _apply_rules(theirs, rules) == ours:
                from_manifest[ours] = theirs
                break
    return from_manifest


def _nomad_candidates(ours: str) -> list[str]:
    """The released names that could map to ``ours`` (inverse of the rename table, by substitution)."""
    s = ours
    for a, b in (("encoder.obs_proj.", "vision_encoder.compress_obs_enc."),
                 ("encoder.goal_proj.", "vision_encoder.compress_goal_enc."),
                 ("encoder.transformer.", "vision_encoder.sa_encoder."), ("encoder.", "vision_encoder."),
                 ("noise_net.time_mlp.0.", "noise_pred_net.diffusion_step_encoder.1."),
                 ("noise_net.time_mlp.2.", "noise_pred_net.diffusion_step_encoder.3."),
                 ("noise_net.final.0.conv.", "noise_pred_net.final_conv.0.block.0."),
                 ("noise_net.final.0.norm.", "noise_pred_net.final_conv.0.block.1."),
                 ("noise_net.final.1.", "noise_pred_net.final_conv.1."),
                 ("noise_net.down.", "noise_pred_net.down_modules."), ("noise_net.up.", "noise_pred_net.up_modules."),
                 ("noise_net.mid.", "noise_pred_net.mid_modules."), ("dist_head.", "dist_pred_net.network.")):
        if s.startswith(a):
            s = b + s[len(a):]
            break
    for pat, rep in ((".block1.conv.", ".blocks.0.block.0."), (".block1.norm.", ".blocks.0.block.1."),
                     (".block2.conv.", ".blocks.1.block.0."), (".block2.norm.", ".blocks.1.block.1."),
                     (".film.1.", ".cond_encoder.1."), (".skip.", ".residual_conv.")):
        s = s.replace(pat, rep)
    return [s, re.sub(r"_modules\.(\d+)\.2\.(weight|bias)$", r"_modules.\1.2.conv.\2", s)]


def released_nomad_name(ours: str, rules=None) -> str | None:
    """The visualnav-transformer name of one of our NoMaD tensors (None: their model has no such tensor); the
    inverse of the rename table, checked by applying the table forward."""
    rules = rules or _nomad_rules()
    for theirs in _nomad_candidates(ours):
        if _apply_rules(theirs, rules) == ours:
            return theirs
    return None


NOMAD_POS_ENC = "vision_encoder.positional_encoding.pos_enc"
UNUSED_FILE = "released_unused.safetensors"  # an imported NoMaD's tensors that our model does not hold
NOMAD_DROPPED = {
    "vision_encoder.sa_layer.": "the template nn.TransformerEncoderLayer NoMaD_ViNT keeps registered after "
                                "handing it to nn.TransformerEncoder (which deep-copies it); its forward never "
                                "calls it, so it holds untrained initial values",
}


def nomad_policy_config(orig: dict) -> dict:
    """Our PolicyConfig (as a dict) for a NoMaD trained with the original configuration ``orig``."""
    size = orig["image_size"]
    size = [size, size] if isinstance(size, int) else list(size)
    if len(size) != 2 or int(size[0]) != int(size[1]):
        raise ValueError(f"image_size {size}: our policies take square frames; the original resized to "
                         "(width, height), pass a square size")
    if str(orig.get("obs_encoder", "efficientnet-b0")) != "efficientnet-b0":
        raise ValueError(f"obs_encoder {orig['obs_encoder']!r}: only efficientnet-b0 (the released NoMaD) imports")
    return {
        "image_size": int(size[0]),
        "context": int(orig["context_size"]) + 1,
        "horizon": int(orig["len_traj_pred"]),
        "encoding": int(orig["encoding_size"]),
        "num_layers": int(orig["mha_num_attention_layers"]),
        "num_heads": int(orig["mha_num_attention_heads"]),
        "ff_mult": int(orig["mha_ff_dim_factor"]),
        "dropout": 0.1,  # NoMaD_ViNT leaves nn.TransformerEncoderLayer's default
        "goal_mask_prob": float(orig["goal_mask_prob"]),
        "max_goal_dist": int(orig["distance"]["max_dist_cat"]),
        "alpha": float(orig["alpha"]),
        "down_dims": [int(x) for x in orig["down_dims"]],
        "time_embed_dim": 256,  # diffusion_step_embed_dim: diffusion_policy's default
        "unet_kernel": 3,  # diffusion_policy's default kernel_size
        "unet_groups": 8,
        "cond_predict_scale": bool(orig["cond_predict_scale"]),
        "pool_dropout": 0.2,  # efficientnet-b0's dropout_rate, applied with include_top
        "groupnorm_eps": 1e-5,
        "num_steps": int(orig["num_diffusion_iters"]),
        "beta_schedule": "squaredcos_cap_v2",
        "ema_power": 0.75,
        "effnet": {"name": "efficientnet-b0"},
    }


def map_nomad(state: dict[str, torch.Tensor], model, path: Path, normaliser=None, extra_tokens: int = 0,
              what: str = "NoMaD", provided: dict[str, torch.Tensor] | None = None,
              provided_origin: dict[str, str] | None = None) -> tuple[dict, dict, dict]:
    """(our state dict, report, the file's tensors our model does not hold) for a visualnav-transformer NoMaD
    state dict; strict. The third part (the position table and the template layer) is kept in an imported
    NoMaD's checkpoint (:data:`UNUSED_FILE`) so that ``export nomad`` writes the file back bit for bit.

    ``normaliser`` (delta min, delta max): the action statistics of the original config (not in the file).
    ``extra_tokens``: tokens beyond [obs_1..obs_C, goal] in the position table (FlowNav: 1, the depth token).
    ``provided``: tensors already mapped to our names by the caller (FlowNav's depth branch), with
    ``provided_origin`` (our name -> the file's) to name them in errors.
    """
    from ..metricnet.model import sinusoidal_table

    if "cond_predict_scale" in model.cfg.__dataclass_fields__ and model.cfg.cond_predict_scale:
        raise ReleasedLayoutError(f"{path}: a NoMaD with cond_predict_scale True (FiLM scale) is not imported: the "
                           "original applies scale * h + bias, ours (1 + scale) * h + shift; the released model "
                           "uses cond_predict_scale False")
    rules = _nomad_rules()
    mapped, unmapped, dropped, origin = {}, [], [], {}
    pos = None
    for k, v in state.items():
        if k == NOMAD_POS_ENC:
            pos = v
            continue
        if any(k.startswith(p) for p in NOMAD_DROPPED):
            dropped.append(k)
            continue
        ours = _apply_rules(k, rules)
        if ours is None:
            unmapped.append(k)
        else:
            mapped[ours] = v
            origin[ours] = k
    if unmapped:
        raise _unmapped_error(path, unmapped, what)
    C, E = model.cfg.context, model.cfg.encoding
    T = C + 1 + extra_tokens
    if pos is None:
        raise ReleasedLayoutError(f"{path}: no {NOMAD_POS_ENC}: not a visualnav-transformer {what} state dict")
    if tuple(pos.shape) != (1, T, E):
        fix = (f"Fix: pass --original-config with the file's context_size (here {pos.shape[1] - 2 - extra_tokens})"
               if what == "NoMaD" else f"the released {what} has context_size {C - 1}")
        raise ReleasedLayoutError(
            f"{path}: {NOMAD_POS_ENC} has shape {tuple(pos.shape)}, the configuration expects (1, {T}, {E}) "
            f"(context_size {C - 1} + current frame + goal" + (" + depth" if extra_tokens else "") + f"). {fix}"
        )
    table = sinusoidal_table(T, E)[None]
    if not torch.allclose(pos.float(), table, atol=1e-5):
        raise ReleasedLayoutError(f"{path}: {NOMAD_POS_ENC} is not the fixed sinusoidal table NoMaD builds (max difference "
                           f"{(pos.float() - table).abs().max():.3g}); the file was modified")
    if provided:
        mapped.update(provided)
        origin.update(provided_origin or {})
    n_file = len(mapped)
    if normaliser is not None:
        mapped["normaliser.dmin"] = torch.tensor([float(x) for x in normaliser[0]])
        mapped["normaliser.dmax"] = torch.tensor([float(x) for x in normaliser[1]])
    weights = strict_fill(model, mapped, path, what, provided_elsewhere=("normaliser.",),
                          origin=_nomad_expected_names(model, rules) | (provided_origin or {}) | origin)
    unused = {NOMAD_POS_ENC: pos, **{k: state[k] for k in dropped}}
    report = {
        "mapped": n_file,
        "checked": {NOMAD_POS_ENC: "equals the sinusoidal position table our encoder computes"},
        "dropped": {p + "*": f"{sum(1 for d in dropped if d.startswith(p))} tensors: {why}"
                    for p, why in NOMAD_DROPPED.items()},
    }
    return weights, report, unused


# ----------------------------------------------------------------------------------------------- MetricNet


COMPILE_PREFIX = "_orig_mod."


def map_metricnet(state: dict[str, torch.Tensor], model: ReleasedMetricNet, path: Path) -> tuple[dict, dict]:
    prefixed = [k for k in state if k.startswith(COMPILE_PREFIX)]
    if prefixed and len(prefixed) != len(state):
        plain = [k for k in state if not k.startswith(COMPILE_PREFIX)]
        raise _unmapped_error(path, plain, "MetricNet (every key carries _orig_mod.)")
    state = {k[len(COMPILE_PREFIX):] if prefixed else k: v for k, v in state.items()}
    depth = {"pretrained." + k[len("depth_encoder."):]: v for k, v in state.items() if k.startswith("depth_encoder.")}
    rest = {k: v for k, v in state.items() if not k.startswith("depth_encoder.")}
    try:
        depth_mapped = map_depth_anything_keys(depth, path)
    except WeightsError as e:
        raise ReleasedLayoutError(str(e).replace("pretrained.", "depth_encoder.")) from e
    mapped = {"depth_encoder." + k: v for k, v in depth_mapped.items()}
    own = model.state_dict()
    unknown = [k for k in rest if k not in own]
    if unknown:
        raise _unmapped_error(path, [(COMPILE_PREFIX if prefixed else "") + k for k in unknown], "MetricNet")
    mapped.update(rest)
    pre = COMPILE_PREFIX if prefixed else ""
    origin = {k: pre + k for k in model.state_dict() if not k.startswith("depth_encoder.")}
    weights = strict_fill(model, mapped, path, "MetricNet", origin=origin)
    report = {"mapped": len(mapped), "prefix": COMPILE_PREFIX if prefixed else "",
              "depth_encoder": "Depth-Anything-V2 DINOv2 names -> transformers Dinov2Model (qkv split)"}
    return weights, report


# ----------------------------------------------------------------------------------------------- run folders
def _original_config(path: str | Path | None) -> tuple[dict, str]:
    cfg = json.loads(json.dumps(NOMAD_ORIGINAL_CONFIG))
    if path is None:
        return cfg, "built-in (the released train/config/nomad.yaml and data_config.yaml)"
    from ...core.untrusted import yaml_file

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such original config file (--original-config)")
    given = yaml_file(p, what="original config file (--original-config)")
    if not isinstance(given, dict):
        raise ValueError(f"{p}: not a YAML mapping")
    if "model_type" in given and given["model_type"] != "nomad":
        raise ValueError(f"{p}: model_type {given['model_type']!r}, expected nomad")
    from ...core.settings import check_like

    for k in cfg:  # the keys the import reads, each checked against the built-in's type and bounds
        if k in given:
            cfg[k] = check_like(k, given[k], NOMAD_ORIGINAL_CONFIG[k], file=p)
    if isinstance(given.get("action_stats"), dict) and "min" in given["action_stats"]:  # a data_config.yaml passed as well / instead
        cfg["action_stats"] = given["action_stats"]
    return cfg, str(p)


def _write_run(out: Path, kind: str, weights: dict, meta: dict, ema: bool, extra: dict | None = None) -> Path:
    import yaml

    from . import checkpoint as ckpt

    out = Path(out)
    if (out / ckpt.LAST).exists():
        raise ValueError(f"{out}: already holds a run; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump({"kind": kind, "imported": meta["weights"]["import"],
                                                     "model": meta["model"]}, sort_keys=False))
    return ckpt.save_checkpoint(out, 0, weights, meta, {"imported": True}, ema_weights=weights if ema else None,
                                keep=1, extra=extra)



def _gnm_policy_meta(orig: dict, stats_source: str) -> dict:
    """The ``action_normalisation`` and ``labels`` records of an imported NoMaD-family policy, from its original
    training config (the same keys for NoMaD and FlowNav)."""
    st = orig["action_stats"]
    amin, amax = orig["action"]["min_dist_cat"], orig["action"]["max_dist_cat"]
    return {
        "action_normalisation": {
            "delta_min": [float(x) for x in st["min"]], "delta_max": [float(x) for x in st["max"]],
            "source": stats_source,
            "mapping": "actions = (delta - min) / (max - min) * 2 - 1 per axis; waypoints = cumsum(delta)",
        },
        "labels": {
            "horizon": int(orig["len_traj_pred"]),
            "waypoints": "the next len_traj_pred positions in the current robot frame (x forward, y left) divided "
                         "by the dataset's metric_waypoint_spacing x waypoint_spacing (normalize: True)",
            "distance": f"temporal distance to the goal in frames, classes {orig['distance']['min_dist_cat']}.."
                        f"{orig['distance']['max_dist_cat']}",
            "action_mask": f"actions trained for goals {amin} < d < {amax} frames away (action.min/max_dist_cat)",
            "goal_mask_prob": float(orig["goal_mask_prob"]),
        },
    }

def import_nomad(file: str | Path, out: str | Path, original_config: str | Path | None = None) -> Path:
    from ..nomad.model import NoMaD

    path = Path(file)
    state, digest = read_released(path)
    if any(k.startswith("vision_encoder.depth_encoder.") or k.startswith("vision_encoder.compress_depth_enc.")
           for k in state):
        raise ReleasedLayoutError(f"{path}: has a depth encoder (vision_encoder.depth_encoder.*, compress_depth_enc): a "
                           "FlowNav / NoMaD-with-depth checkpoint, not the released NoMaD; see `import flownav`")
    orig, orig_src = _original_config(original_config)
    mcfg = nomad_policy_config(orig)
    st = orig["action_stats"]
    with torch.device("meta"):  # shapes and names only: every value comes from the file (or the config)
        model = NoMaD(mcfg, tuple(st["min"]), tuple(st["max"]))
    weights, report, unused = map_nomad(state, model, path, normaliser=(st["min"], st["max"]))
    report["kept_unused"] = {"file": UNUSED_FILE, "tensors": len(unused),
                             "why": "written back unchanged by `export nomad`"}
    meta = {
        "format": 1,
        "kind": "nomad",
        "imported": True,
        "model": model.cfg.to_dict(),
        **_gnm_policy_meta(orig, "visualnav-transformer train/vint_train/data/data_config.yaml action_stats"),
        "preprocessing": dict(kind_of("nomad").preprocessing(model.cfg),
                              original="4:3 centre crop, PIL resize to image_size, ToTensor, ImageNet mean/std "
                                       "(vint_train.data.data_utils / deployment transform_images)"),
        "weights": {"import": {"file": str(path.resolve()), "sha256": digest, "format": "visualnav-transformer "
                               "NoMaD state dict", "source": NOMAD_SOURCE, "original_config": orig,
                               "original_config_from": orig_src, **report}},
        "step": 0,
        "epoch": 0,
    }
    return _write_run(Path(out), "nomad", weights, meta, ema=True, extra={UNUSED_FILE: unused})


def import_metricnet(file: str | Path, out: str | Path) -> Path:

    path = Path(file)
    state, digest = read_released(path)
    with torch.device("meta"):  # shapes and names only: every value comes from the file
        model = ReleasedMetricNet()
    weights, report = map_metricnet(state, model, path)
    meta = {
        "format": 1,
        "kind": "scalenet",
        "architecture": RELEASED_METRICNET,
        "imported": True,
        "model": model.cfg.to_dict(),
        "labels": {"horizon": model.cfg.horizon,
                   "phi_definition": "mean distance between consecutive waypoints (origin included) in metres; "
                                     "the model outputs millimetres (the loss compares with phi * 1000)",
                   "waypoints": "len_traj_pred 8 positions in the current robot frame divided by phi (mean step 1)"},
        "preprocessing": dict(kind_of("scalenet").preprocessing(model.cfg),
                              original="4:3 centre crop, PIL resize to 224 x 224, ToTensor, ImageNet mean/std "
                                       "(metricnet/data/utils.py resize_and_aspect_crop + train.py transform)"),
        "weights": {"import": {"file": str(path.resolve()), "sha256": digest,
                               "format": "utn-air/metricnet MetricNet state dict (torch.compile)",
                               "source": METRICNET_SOURCE, **report}},
        "step": 0,
        "epoch": 0,
    }
    return _write_run(Path(out), "scalenet", weights, meta, ema=False)


# ----------------------------------------------------------------------------------------------- FlowNav
FLOWNAV_DEPTH = "vision_encoder.depth_encoder."
FLOWNAV_COMPRESS = "vision_encoder.compress_depth_enc."
FLOWNAV_COMPRESS_PARTS = {"2.weight": "depth_proj.2.weight", "2.bias": "depth_proj.2.bias"}


def flownav_policy_config(orig: dict) -> dict:
    """Our PolicyConfig (as a dict) for the benchmark's FlowNav trained with the original configuration ``orig``."""
    d = nomad_policy_config(orig)
    depth = orig["depth"]
    enc = str(depth["depth_encoder"])
    if enc != "vits":
        raise ValueError(f"depth.depth_encoder {enc!r}: only vits (DINOv2 ViT-S/14, the released FlowNav) imports")
    layers = [int(x) for x in depth["dino_layer_idx"][enc]]
    hidden = int(depth["out_dim"][enc])
    d.update({
        "num_steps": int(orig["ode_time_points"]) - 1,  # Euler over linspace(0, 1, n): n - 1 steps of 1 / (n - 1)
        "flow_time_scale": 1.0,  # the U-Net embeds t in [0, 1] itself
        "depth_branch": "nomad_vint",
        "depth_layer": layers[-1],  # get_intermediate_layers(...)[-1]: the last listed block, LayerNorm'd
        "depth_pool": int(depth["pool_dim"]),
        "depth_image_size": d["image_size"] + 2,  # F.pad(frame, (1, 1, 1, 1)): 96 -> 98 = 7 patches of 14
        "depth": {"hidden_size": hidden, "num_hidden_layers": 12, "num_attention_heads": 6, "patch_size": 14,
                  "pretrain_image_size": 518, "mlp_ratio": 4, "frozen": True},
    })
    return d


def _dav2_origin(model: nn.Module) -> dict[str, str]:
    """Our depth-encoder name -> the released file's, for every tensor of our DINOv2 (names missing tensors)."""
    from .weights import depth_anything_encoder_names, to_naming_of

    ours = model.depth_encoder.state_dict().keys()
    out = {}
    for name in depth_anything_encoder_names(model.cfg.depth.num_hidden_layers):
        for k in to_naming_of(map_depth_anything_keys({name: torch.zeros(3)}, Path(name)), ours):
            out["depth_encoder." + k] = FLOWNAV_DEPTH + name[len("pretrained."):]
    return out


def map_flownav(state: dict[str, torch.Tensor], model, path: Path, normaliser=None) -> tuple[dict, dict]:
    """(our state dict, report) for the benchmark FlowNav's state dict (NoMaD_ViNT with a depth encoder); strict."""
    from .weights import to_naming_of

    depth = {"pretrained." + k[len(FLOWNAV_DEPTH):]: v for k, v in state.items() if k.startswith(FLOWNAV_DEPTH)}
    compress = {k: v for k, v in state.items() if k.startswith(FLOWNAV_COMPRESS)}
    rest = {k: v for k, v in state.items() if k not in compress and not k.startswith(FLOWNAV_DEPTH)}
    origin = _dav2_origin(model)
    known = set(origin.values())
    odd = [k for k in compress if k[len(FLOWNAV_COMPRESS):] not in FLOWNAV_COMPRESS_PARTS]
    odd += [FLOWNAV_DEPTH + k[len("pretrained."):] for k in depth
            if FLOWNAV_DEPTH + k[len("pretrained."):] not in known]
    if odd:
        raise _unmapped_error(path, odd, "FlowNav")
    depth_mapped = map_depth_anything_keys(depth, path)
    own_depth = model.depth_encoder.state_dict().keys()
    provided = {"depth_encoder." + k: v for k, v in to_naming_of(depth_mapped, own_depth).items()}
    for k, v in compress.items():
        ours = FLOWNAV_COMPRESS_PARTS[k[len(FLOWNAV_COMPRESS):]]
        provided[ours] = v
        origin[ours] = k
    for ours, theirs in FLOWNAV_COMPRESS_PARTS.items():
        origin[theirs] = FLOWNAV_COMPRESS + ours
    weights, report, _unused = map_nomad(rest, model, path, normaliser=normaliser, extra_tokens=1, what="FlowNav",
                                provided=provided, provided_origin=origin)
    report["mapped"] = report["mapped"] - len(provided) + len(depth) + len(compress)  # the file's tensors
    report["depth_encoder"] = "Depth-Anything-V2 DINOv2 names -> transformers Dinov2Model (qkv split)"
    return weights, report


def import_flownav(file: str | Path, out: str | Path) -> Path:
    from ..nomad.flownav import FlowNav

    path = Path(file)
    state, digest = read_released(path)
    if not any(k.startswith(FLOWNAV_DEPTH) for k in state):
        raise ReleasedLayoutError(f"{path}: no {FLOWNAV_DEPTH}* tensors: not a FlowNav checkpoint (a NoMaD? use "
                                  "`import nomad`)")
    orig = json.loads(json.dumps(FLOWNAV_ORIGINAL_CONFIG))
    mcfg = flownav_policy_config(orig)
    st = orig["action_stats"]
    with torch.device("meta"):  # shapes and names only: every value comes from the file (or the config)
        model = FlowNav(mcfg, tuple(st["min"]), tuple(st["max"]))
    weights, report = map_flownav(state, model, path, normaliser=(st["min"], st["max"]))
    meta = {
        "format": 1,
        "kind": "flownav",
        "imported": True,
        "model": model.cfg.to_dict(),
        **_gnm_policy_meta(orig, "metricnet/data/data_config.yaml action_stats (flownav/data/data_config.yaml: "
                                 "the same)"),
        "preprocessing": dict(kind_of("flownav").preprocessing(model.cfg),
                              original="4:3 centre crop, PIL resize to image_size, ToTensor, ImageNet mean/std "
                                       "(metricnet/benchmark/models_utils.py transform_images_nomad); the depth "
                                       "encoder reads the normalised current frame zero-padded by 1 px"),
        "sampling": {"steps": model.cfg.num_steps, "original": "torchdiffeq.odeint(v, x0, torch.linspace(0, 1, 10), "
                     "method='euler'): Euler steps at t = 0, 1/9, ..., 8/9 from x0 ~ N(0, I), the U-Net given t"},
        "weights": {"import": {"file": str(path.resolve()), "sha256": digest, "format": "utn-air FlowNav state dict "
                               "(NoMaD_ViNT with a DINOv2 depth encoder)", "source": FLOWNAV_SOURCE,
                               "original_config": orig, **report}},
        "step": 0,
        "epoch": 0,
    }
    return _write_run(Path(out), "flownav", weights, meta, ema=True)
