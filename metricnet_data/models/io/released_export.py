"""Run folders back in the authors' checkpoint layout: ``export nomad`` and ``export scalenet``.

The inverse of ``released.py``. The written ``.pth`` is what the original code loads:

* NoMaD -> robodhruv/visualnav-transformer ``nomad.pth``: a plain state dict (``torch.save(model.state_dict())``
  of their ``NoMaD(vision_encoder=NoMaD_ViNT, noise_pred_net=ConditionalUnet1D, dist_pred_net=DenseNetwork)``),
  float32, no prefix. Their ``deployment/src/utils.py`` ``load_model`` builds the model from the YAML written
  beside it (their ``train/config/nomad.yaml`` keys) and loads the file; every name and shape matches, so it
  also loads with ``strict=True``. Besides our tensors (renamed) the file holds the two things their module
  registers and ours computes or lacks: ``vision_encoder.positional_encoding.pos_enc`` (their sinusoidal table,
  computed their way) and ``vision_encoder.sa_layer.*`` (the template layer ``nn.TransformerEncoder`` deep-copies,
  never called by their forward). A run imported from their file keeps the file's own values of both
  (``released_unused.safetensors``), so export after import gives the file back tensor for tensor; for a run
  trained here the template layer holds the initial values of a freshly built layer (seed 0).
  The EMA weights are exported by default: their training evaluates with the EMA model and saves it as
  ``ema_{epoch}.pth``, and our policies sample with it too (``--weights model`` exports the raw weights).
  Their deployment reads the action statistics from ``train/vint_train/data/data_config.yaml``
  (``action_stats``), not from the model config: the YAML carries them and the command says when they differ.
* MetricNet -> utn-air/metricnet ``latest.pth``: ``torch.save(model.state_dict())`` of the ``torch.compile``'d
  model, so every key carries ``_orig_mod.`` (their benchmark strips it with
  ``consume_prefix_in_state_dict_if_present`` and loads with ``strict=True``); the DINOv2 encoder under
  Depth-Anything-V2's names (q/k/v joined into ``attn.qkv``), BatchNorm statistics included. Only runs of the
  released architecture export (``import scalenet``); our own MetricNet (``train scalenet``) is a different
  network (see :data:`METRICNET_DIFFERENCES`). There is no EMA in their MetricNet training, nor in ours.

Both refuse an existing output without ``force`` and write atomically (temporary file, fsync, rename).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import torch

from ...core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from . import checkpoint as ckpt
from ..metricnet.released_arch import RELEASED_METRICNET
from .released import (
    COMPILE_PREFIX,
    NOMAD_ORIGINAL_CONFIG,
    NOMAD_POS_ENC,
    NOMAD_SOURCE,
    METRICNET_SOURCE,
    UNUSED_FILE,
    released_nomad_name,
)

NOMAD_TEMPLATE = "vision_encoder.sa_layer."
AUX_PREFIX = "aux_head."  # the CPU recipes' training-only waypoint head: sampling never calls it

METRICNET_DIFFERENCES = (
    "our MetricNet (train scalenet) projects the EfficientNet tokens with a Linear + LayerNorm residual MLP "
    "(image_proj) where the released one uses a convolutional residual block with squeeze-excite and BatchNorm "
    "(img_proj), projects the depth tokens with one LayerNorm residual MLP where it uses n_lin_res_blocks "
    "Linear-BatchNorm blocks (depth_project), uses exact GELU where it uses tanh-GELU, and has no "
    "positional_encoding buffer; the weights cannot be renamed into that network"
)


class ExportError(ValueError):
    """A run that cannot be written in the authors' layout (names the run and why)."""


# ----------------------------------------------------------------------------------------------- writing
def _check_out(out: Path, force: bool, *others: Path) -> None:
    for p in (out, *others):
        if p.is_dir():
            raise ExportError(f"{p}: is a folder; pass a file name, e.g. {p / 'nomad.pth'}")
        if (p.exists() or p.is_symlink()) and not force:
            raise ExportError(f"{p}: exists; pass --force to overwrite it")
    if not out.parent.is_dir():
        raise ExportError(f"{out.parent}: no such folder for --out")


def _write_pth(out: Path, state: dict[str, torch.Tensor]) -> None:
    from ...store.layout import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(out, buf.getvalue())


def _write_text(out: Path, text: str) -> None:
    from ...store.layout import atomic_write_bytes

    atomic_write_bytes(out, text.encode("utf-8"))


def yaml_path(out: Path) -> Path:
    """The config written beside ``out``: ``nomad.pth`` -> ``nomad.yaml``."""
    return out.with_suffix(".yaml")


def _read_run(run: Path, kinds: tuple[str, ...], command: str) -> tuple[Path, dict]:
    folder = ckpt.latest_checkpoint(run)
    meta = ckpt.read_meta(folder).to_dict()
    kind = meta.get("kind")
    if kind not in kinds:
        other = {"nomad": "export nomad", "scalenet": "export scalenet"}.get(kind)
        hint = f" (use `{other}`)" if other else ""
        raise ExportError(f"{run}: a {kind!r} run; `{command}` writes {' / '.join(kinds)} runs{hint}")
    if not isinstance(meta.get("model"), dict):
        raise ExportError(f"{folder / 'meta.json'}: no model configuration; the run is damaged")
    return folder, meta


MAX_CONTEXT = 64  # frames: bounds the position table written for a crafted meta.json


def _guarded(folder: Path, fn, *args):
    """``fn(*args)``, a malformed model configuration in meta.json (wrong types, missing keys) as an ExportError."""
    try:
        return fn(*args)
    except (ExportError, ckpt.CheckpointError):
        raise
    except (TypeError, KeyError, AttributeError, ValueError, IndexError, OverflowError) as e:
        raise ExportError(f"{folder / 'meta.json'}: its model configuration does not describe a model that can be "
                          f"built ({type(e).__name__}: {e}); the run is damaged") from None


def _float32(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Their dtypes: float32 for every floating tensor (BatchNorm's num_batches_tracked stays int64)."""
    return {k: (v.to(torch.float32) if v.is_floating_point() else v).contiguous().clone() for k, v in state.items()}


def _check_against_model(model: torch.nn.Module, state: dict[str, torch.Tensor], f: Path) -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    wrong = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or extra or wrong:
        raise ExportError(f"{f}: does not hold the model its meta.json describes (missing {missing[:4]}, "
                          f"unexpected {extra[:4]}, other shapes {wrong[:4]}); the run is damaged")


# ----------------------------------------------------------------------------------------------- NoMaD
def nomad_refusals(meta: dict) -> list[str]:
    """Why a nomad run's model is not the original NoMaD (empty when it is)."""
    m = meta["model"]
    why = []
    if m.get("features"):
        why.append("it is a cached-feature policy (model.features: a frozen EfficientNet-Lite0 trunk with late "
                   "fusion of the goal at the feature-map level); the original encodes pixels with two "
                   "EfficientNet-B0s and stacks the goal with the current frame on channels")
    enc = m.get("encoder", "effnet")
    eff = m.get("effnet") or {}
    if enc not in (None, "effnet"):
        why.append(f"its image encoder is {enc!r}; the original NoMaD_ViNT builds efficientnet-b0")
    elif eff.get("name", "efficientnet-b0") != "efficientnet-b0" or eff.get("width_coefficient") is not None \
            or eff.get("depth_coefficient") is not None:
        why.append(f"its EfficientNet is {eff} (a scaled B0); the original builds the exact efficientnet-b0")
    checks = [
        ("cond_predict_scale", False, "FiLM with scale: the original's deployment config uses shift only, and its "
                                      "scale is applied as scale * h + bias, ours as (1 + scale) * h + shift"),
        ("unet_kernel", 3, "ConditionalUnet1D is built with its default kernel_size 3"),
        ("unet_groups", 8, "ConditionalUnet1D is built with its default n_groups 8"),
        ("time_embed_dim", 256, "ConditionalUnet1D is built with its default diffusion_step_embed_dim 256"),
        ("groupnorm_eps", 1e-5, "replace_bn_with_gn builds nn.GroupNorm with eps 1e-5"),
        ("beta_schedule", "squaredcos_cap_v2", "the deployment's DDPMScheduler uses squaredcos_cap_v2"),
    ]
    for key, want, reason in checks:
        have = m.get(key)
        ok = have is not None and (math.isclose(float(have), want, rel_tol=1e-9) if isinstance(want, float)
                                   else have == want)
        if not ok:
            why.append(f"model.{key} is {have!r}, the original's {want!r} ({reason})")
    if int(m.get("encoding", 256)) == 1280:
        why.append("encoding 1280: the original then has no compress_*_enc layers (nn.Identity)")
    return why


def _their_pos_enc(length: int, dim: int) -> torch.Tensor:
    """vint_train's PositionalEncoding table (1, length, dim), computed the way it computes it."""
    pos = torch.arange(0, length, dtype=torch.float).unsqueeze(1)
    div = torch.exp(torch.arange(0, dim, 2).float() * (-math.log(10000.0) / dim))
    t = torch.zeros(length, dim)
    t[:, 0::2] = torch.sin(pos * div)
    t[:, 1::2] = torch.cos(pos * div)
    return t.unsqueeze(0)


def _template_layer(E: int, heads: int, ff: int) -> dict[str, torch.Tensor]:
    """A freshly initialised nn.TransformerEncoderLayer as NoMaD_ViNT registers it (seed 0: the same bytes)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        layer = torch.nn.TransformerEncoderLayer(E, heads, ff, activation="gelu", batch_first=True, norm_first=True)
    return {NOMAD_TEMPLATE + k: v.detach() for k, v in layer.state_dict().items()}


def nomad_original_config(meta: dict) -> dict:
    """The original's train/config/nomad.yaml model keys for a run (what their deployment reads)."""
    m = meta["model"]
    st = meta.get("action_normalisation") or {}
    amin = (((meta.get("weights") or {}).get("import") or {}).get("original_config") or {}).get("action") \
        or NOMAD_ORIGINAL_CONFIG["action"]
    s = int(m["image_size"])
    return {
        "model_type": "nomad",
        "vision_encoder": "nomad_vint",
        "encoding_size": int(m["encoding"]),
        "obs_encoder": "efficientnet-b0",
        "attn_unet": False,
        "cond_predict_scale": False,
        "mha_num_attention_heads": int(m["num_heads"]),
        "mha_num_attention_layers": int(m["num_layers"]),
        "mha_ff_dim_factor": int(m["ff_mult"]),
        "down_dims": [int(x) for x in m["down_dims"]],
        "num_diffusion_iters": int(m["num_steps"]),
        "goal_mask_prob": float(m["goal_mask_prob"]),
        "normalize": True,
        "context_type": "temporal",
        "context_size": int(m["context"]) - 1,
        "alpha": float(m["alpha"]),
        "distance": {"min_dist_cat": 0, "max_dist_cat": int(m["max_goal_dist"])},
        "action": {"min_dist_cat": int(amin["min_dist_cat"]), "max_dist_cat": int(amin["max_dist_cat"])},
        "len_traj_pred": int(m["horizon"]),
        "learn_angle": False,
        "image_size": [s, s],
        # not read from this file by their code: train/vint_train/data/data_config.yaml's action_stats
        "action_stats": {"min": [float(x) for x in st.get("delta_min", NOMAD_ORIGINAL_CONFIG["action_stats"]["min"])],
                         "max": [float(x) for x in st.get("delta_max", NOMAD_ORIGINAL_CONFIG["action_stats"]["max"])]},
    }


def nomad_state(folder: Path, meta: dict, weights: str = "ema") -> tuple[dict[str, torch.Tensor], dict]:
    """(the state dict in visualnav-transformer's layout, report) of a nomad checkpoint folder."""
    from ..nomad.model import NoMaD

    m = meta["model"]
    f = ckpt.weights_file(folder, ema=weights == "ema")
    used = "ema" if f.name == "ema.safetensors" else "model"
    state = ckpt.read_weights(folder, ema=weights == "ema")
    st = meta.get("action_normalisation") or {}
    with torch.device("meta"):
        model = NoMaD(m, tuple(st.get("delta_min", NOMAD_DELTA_MIN)), tuple(st.get("delta_max", NOMAD_DELTA_MAX)))
    _check_against_model(model, state, f)
    out: dict[str, torch.Tensor] = {}
    dropped = []
    for k in model.state_dict():  # the model's registration order (a file's order may differ)
        v = state[k]
        if k.startswith("normaliser."):
            continue  # the action statistics: their data_config.yaml (the YAML beside the file carries them)
        if k.startswith(AUX_PREFIX):
            dropped.append(k)
            continue
        theirs = released_nomad_name(k)
        if theirs is None:
            raise ExportError(f"{f}: tensor {k} has no place in the original NoMaD layout; this run's model is "
                              "not the original architecture")
        out[theirs] = v
    C, E = int(m["context"]), int(m["encoding"])
    if not 1 <= C <= MAX_CONTEXT:
        raise ExportError(f"{folder / 'meta.json'}: model.context {C}: expected 1..{MAX_CONTEXT} frames")
    unused_f = folder / UNUSED_FILE
    kept = _read_unused(unused_f) if unused_f.is_file() else {}
    template = {k: v for k, v in kept.items() if k.startswith(NOMAD_TEMPLATE)}
    fresh = _template_layer(E, int(m["num_heads"]), int(m["ff_mult"]) * E)
    if set(template) != set(fresh) or any(tuple(template[k].shape) != tuple(v.shape) for k, v in fresh.items()):
        template, template_from = fresh, "a freshly initialised layer (seed 0; their forward never calls it)"
    else:
        template_from = f"the imported file's values ({UNUSED_FILE})"
    pos = kept.get(NOMAD_POS_ENC)
    if pos is None or tuple(pos.shape) != (1, C + 1, E):
        pos, pos_from = _their_pos_enc(C + 1, E), "computed as vint_train's PositionalEncoding does"
    else:
        pos_from = f"the imported file's values ({UNUSED_FILE})"
    # their registration order: encoders, compressions, positions, template layer, transformer, U-Net, distance
    ordered: dict[str, torch.Tensor] = {}
    for k, v in out.items():
        if k.startswith("vision_encoder.sa_encoder.") and NOMAD_POS_ENC not in ordered:
            ordered[NOMAD_POS_ENC] = pos
            ordered.update(template)
        ordered[k] = v
    if NOMAD_POS_ENC not in ordered:
        ordered[NOMAD_POS_ENC] = pos
        ordered.update(template)
    report = {"weights": used, "file": str(f), "tensors": len(ordered), "from_run": len(out),
              "pos_enc": pos_from, "sa_layer": template_from,
              "dropped": {AUX_PREFIX + "*": f"{len(dropped)} tensors: the training-only waypoint head "
                                            "(model.aux_waypoints); sampling never calls it"} if dropped else {}}
    return _float32(ordered), report


def _read_unused(f: Path) -> dict[str, torch.Tensor]:
    from ...core.untrusted import safetensors_load

    ckpt.tensor_shapes(f)  # a clear error for a damaged header
    return safetensors_load(f)


def export_nomad(run: str | Path, out: str | Path, force: bool = False, weights: str = "ema") -> dict:
    """Write ``run`` as visualnav-transformer's ``nomad.pth`` (+ ``nomad.yaml`` beside it); returns a report."""
    import yaml

    run, out = Path(run), Path(out)
    if weights not in ("ema", "model"):
        raise ExportError(f"--weights {weights!r}: ema or model")
    folder, meta = _read_run(run, ("nomad",), "export nomad")
    why = _guarded(folder, nomad_refusals, meta)
    if why:
        raise ExportError(f"{run}: not exported: its NoMaD is not the original architecture, so their code could "
                          "not load it: " + "; ".join(why) + ". Runs of the paper recipe (train nomad, train/"
                          "nomad.yaml) and imported ones export")
    yml = yaml_path(out)
    _check_out(out, force, yml)
    state, report = _guarded(folder, nomad_state, folder, meta, weights)
    config = _guarded(folder, nomad_original_config, meta)
    header = (
        "# visualnav-transformer model config for the NoMaD exported by metricnet-data\n"
        f"# ({NOMAD_SOURCE['repository']} @ {NOMAD_SOURCE['commit'][:8]}); the keys of train/config/nomad.yaml\n"
        "# that deployment/src/utils.py load_model and navigate.py / explore.py read. Point a models.yaml entry\n"
        "# at it (config_path) and at the .pth (ckpt_path). action_stats is read by their code from\n"
        "# train/vint_train/data/data_config.yaml, not from here: copy it there when it differs.\n"
        f"# weights: {report['weights']} weights of {folder}\n"
    )
    _write_pth(out, state)
    _write_text(yml, header + yaml.safe_dump(config, sort_keys=False))
    orig = NOMAD_ORIGINAL_CONFIG["action_stats"]
    st = config["action_stats"]
    report.update(out=str(out), config=str(yml), action_stats=st,
                  action_stats_differ=[float(x) for x in st["min"]] != [float(x) for x in orig["min"]]
                  or [float(x) for x in st["max"]] != [float(x) for x in orig["max"]])
    return report


# ----------------------------------------------------------------------------------------------- MetricNet
RELEASED_FIXED = {"image_size": 224, "horizon": 8, "num_layers": 3, "num_heads": 6, "max_tokens": 307}
DEPTH_VITS = {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6, "patch_size": 14,
              "pretrain_image_size": 518, "mlp_ratio": 4}


def metricnet_refusals(meta: dict) -> list[str]:
    if meta.get("architecture") != RELEASED_METRICNET:
        return [f"it is our MetricNet (train scalenet), not the released architecture: {METRICNET_DIFFERENCES}. "
                "Runs imported with `import scalenet` (architecture metricnet-release-v1) export"]
    m = meta["model"]
    why = [f"model.{k} is {m.get(k)!r}; their MetricNet fixes it at {v}" for k, v in RELEASED_FIXED.items()
           if m.get(k) != v]
    d = m.get("depth") or {}
    why += [f"model.depth.{k} is {d.get(k)!r}; their DINOv2('vits') has {v}" for k, v in DEPTH_VITS.items()
            if d.get(k) != v]
    return why


def metricnet_state(folder: Path, meta: dict) -> tuple[dict[str, torch.Tensor], dict]:
    from ..metricnet.released_arch import ReleasedMetricNet
    from .weights import WeightsError, unmap_depth_anything_keys

    f = ckpt.weights_file(folder, ema=False)
    state = ckpt.read_weights(folder, ema=False)
    with torch.device("meta"):
        model = ReleasedMetricNet(meta["model"])
    _check_against_model(model, state, f)
    depth = {k[len("depth_encoder."):]: v for k, v in state.items() if k.startswith("depth_encoder.")}
    try:
        theirs_depth = unmap_depth_anything_keys(depth, f)
    except WeightsError as e:
        raise ExportError(str(e)) from e
    out: dict[str, torch.Tensor] = {}
    for k in model.state_dict():  # our module tree is theirs: its order; the encoder renamed in place
        v = state[k]
        if k.startswith("depth_encoder."):
            if not any(n.startswith("depth_encoder.") for n in out):
                out.update({"depth_encoder." + n[len("pretrained."):]: t for n, t in theirs_depth.items()})
            continue
        out[k] = v
    out = {COMPILE_PREFIX + k: v for k, v in out.items()}
    return _float32(out), {"weights": "model", "file": str(f), "tensors": len(out), "prefix": COMPILE_PREFIX}


def export_metricnet(run: str | Path, out: str | Path, force: bool = False) -> dict:
    """Write ``run`` as utn-air/metricnet's ``latest.pth`` (+ a YAML with the benchmark's ``scale:`` block)."""
    import yaml

    run, out = Path(run), Path(out)
    folder, meta = _read_run(run, ("scalenet",), "export scalenet")
    why = _guarded(folder, metricnet_refusals, meta)
    if why:
        raise ExportError(f"{run}: not exported: " + "; ".join(why))
    yml = yaml_path(out)
    _check_out(out, force, yml)
    state, report = _guarded(folder, metricnet_state, folder, meta)
    m = meta["model"]
    config = {
        # metricnet/config/metricnet.yaml (training) keys
        "embedding_size": int(m["d_model"]),
        "n_conv_res_blocks": int(m["n_conv_res_blocks"]),
        "n_lin_res_blocks": int(m["n_lin_res_blocks"]),
        "len_traj_pred": int(m["horizon"]),
        # the benchmark configs' block (metricnet/config/*_with_metricnet.yaml), read by get_metricNet
        "scale": {"enabled": True, "weights": str(out.resolve()), "d_model": int(m["d_model"]),
                  "n_conv_res_blocks": int(m["n_conv_res_blocks"]), "n_lin_res_blocks": int(m["n_lin_res_blocks"])},
    }
    header = (
        "# utn-air/metricnet settings for the MetricNet exported by metricnet-data\n"
        f"# ({METRICNET_SOURCE['repository']} @ {METRICNET_SOURCE['commit'][:8]}): the model keys of\n"
        "# metricnet/config/metricnet.yaml and the `scale:` block the benchmark configs hold\n"
        "# (metricnet/benchmark/models_utils.py get_metricNet loads the file strictly).\n"
        f"# weights: model weights of {folder}\n"
    )
    _write_pth(out, state)
    _write_text(yml, header + yaml.safe_dump(config, sort_keys=False))
    report.update(out=str(out), config=str(yml))
    return report
