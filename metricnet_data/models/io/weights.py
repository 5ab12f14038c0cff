"""Loading pretrained encoder weights from local files: strict, hashed, never from the network.

* ``--weights-effnet FILE``: the ImageNet EfficientNet-B0 state dict as efficientnet-pytorch names it
  (``_conv_stem.weight``, ``_blocks.0._depthwise_conv.weight``, ..., ``_fc.weight``), a ``.pth`` loaded with
  ``torch.load(weights_only=True)`` or a ``.safetensors`` file.
* ``--weights-depth FILE``: either the original ``depth_anything_v2_vits.pth`` (keys ``pretrained.*`` for the
  DINOv2 encoder, ``depth_head.*`` for the DPT head, which is not used), a ``.safetensors`` file, or a transformers
  folder (``Dinov2Model`` or ``DepthAnythingForDepthEstimation`` saved with safetensors). Keys are mapped onto
  transformers' ``Dinov2Model`` names by :func:`map_depth_anything_keys`, in whichever attention naming the installed
  transformers uses (4.x ``attention.attention.query``, 5.x ``attention.q_proj``; read from the model itself).

Every mismatch (missing, unexpected, wrong shape) is an error naming the file and the keys.
"""

from __future__ import annotations

import hashlib
import json
import re
import warnings
from pathlib import Path

import torch
from torch import nn


class WeightsError(ValueError):
    """A weight file that does not fit the model (names the file, the keys and the fix)."""


def sha256_of(path: Path) -> str:
    """The sha256 of a weight file (``store.layout.file_sha256``)."""
    from ...store.layout import file_sha256

    return file_sha256(Path(path))


def _read_tensor_file(path: Path) -> dict[str, torch.Tensor]:
    from ...core.untrusted import UntrustedInputError, safetensors_load, torch_load

    try:
        if path.suffix == ".safetensors":
            return safetensors_load(path)
        obj = torch_load(path, what="PyTorch state dict")
    except UntrustedInputError as e:
        raise WeightsError(f"{e}; pass a plain state-dict .pth (read with weights_only=True) or a .safetensors "
                           "file") from None
    for key in ("state_dict", "model"):  # common wrappers
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise WeightsError(f"{path}: not a state dict of tensors; pass the encoder's state-dict file")
    return dict(obj)


def _summarise(keys, limit: int = 8) -> str:
    keys = sorted(keys)
    more = f" ... (+{len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def load_strict(module: nn.Module, state: dict[str, torch.Tensor], path: Path, what: str, assign: bool = False) -> None:
    """Copy ``state`` into ``module`` only if keys and shapes match exactly; else a WeightsError naming them.

    ``assign=True`` takes the file's tensors as the parameters (for a model built on the meta device, no init)."""
    own = module.state_dict()
    missing = set(own) - set(state)
    unexpected = set(state) - set(own)
    wrong = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state))
        if tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys [{_summarise(missing)}]")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys [{_summarise(unexpected)}]")
        if wrong:
            parts.append(f"{len(wrong)} shape mismatches [{'; '.join(wrong[:6])}{' ...' if len(wrong) > 6 else ''}]")
        raise WeightsError(
            f"{path}: does not fit the {what}: " + "; ".join(parts) + ". Fix: pass the weight file of the encoder "
            "this model builds (--weights-effnet: ImageNet EfficientNet-B0; --weights-depth: Depth-Anything-V2 "
            "ViT-S, depth_anything_v2_vits.pth), "
            "or change the model settings in the recipe to match the file."
        )
    module.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=True, assign=assign)


def load_effnet_weights(net: nn.Module, path: str | Path) -> str:
    """Load an efficientnet-pytorch state dict into ``net`` strictly; returns the file's sha256."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such EfficientNet weight file (--weights-effnet)")
    digest = sha256_of(path)
    state = _read_tensor_file(path)
    load_strict(net, state, path, "EfficientNet image encoder (efficientnet-pytorch key names)")
    return digest


_DAV2_BLOCK = re.compile(r"^pretrained\.blocks\.(\d+)\.(.+)$")
_DAV2_BLOCK_PARTS = {
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
    "attn.proj.weight": "attention.o_proj.weight",
    "attn.proj.bias": "attention.o_proj.bias",
    "ls1.gamma": "layer_scale1.lambda1",
    "ls2.gamma": "layer_scale2.lambda1",
    "mlp.fc1.weight": "mlp.fc1.weight",
    "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight",
    "mlp.fc2.bias": "mlp.fc2.bias",
}
_DAV2_TOP = {
    "pretrained.cls_token": "embeddings.cls_token",
    "pretrained.mask_token": "embeddings.mask_token",
    "pretrained.pos_embed": "embeddings.position_embeddings",
    "pretrained.patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
    "pretrained.patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
    "pretrained.norm.weight": "layernorm.weight",
    "pretrained.norm.bias": "layernorm.bias",
}
# The DPT decoder of the original files (``depth_head.*``) -> DepthAnythingForDepthEstimation's neck and head.
# The fusion blocks run in reverse order: refinenet4 is transformers' fusion layer 0.
_DAV2_HEAD = [
    (re.compile(r"^depth_head\.projects\.(\d)\.(weight|bias)$"), "neck.reassemble_stage.layers.{0}.projection.{1}"),
    (re.compile(r"^depth_head\.resize_layers\.([013])\.(weight|bias)$"), "neck.reassemble_stage.layers.{0}.resize.{1}"),
    (re.compile(r"^depth_head\.scratch\.layer([1-4])_rn\.weight$"), "neck.convs.{0-1}.weight"),
    (re.compile(r"^depth_head\.scratch\.refinenet([1-4])\.out_conv\.(weight|bias)$"),
     "neck.fusion_stage.layers.{4-0}.projection.{1}"),
    (re.compile(r"^depth_head\.scratch\.refinenet([1-4])\.resConfUnit([12])\.conv([12])\.(weight|bias)$"),
     "neck.fusion_stage.layers.{4-0}.residual_layer{1}.convolution{2}.{3}"),
    (re.compile(r"^depth_head\.scratch\.output_conv1\.(weight|bias)$"), "head.conv1.{0}"),
    (re.compile(r"^depth_head\.scratch\.output_conv2\.0\.(weight|bias)$"), "head.conv2.{0}"),
    (re.compile(r"^depth_head\.scratch\.output_conv2\.2\.(weight|bias)$"), "head.conv3.{0}"),
]

# transformers names a DINOv2 block's attention projections in two ways: 4.x ``attention.attention.query`` ...
# ``attention.output.dense``, 5.x ``attention.q_proj`` ... ``attention.o_proj``. We map files to 5.x names and then
# to whatever scheme the model we load into uses (read from its own state_dict), so both generations load.
_ATTN_LEGACY_TO_CURRENT = [
    (".attention.attention.query.", ".attention.q_proj."),
    (".attention.attention.key.", ".attention.k_proj."),
    (".attention.attention.value.", ".attention.v_proj."),
    (".attention.output.dense.", ".attention.o_proj."),
]


def uses_legacy_attention_names(keys) -> bool:
    """True when a state dict (its keys) names attention the transformers 4.x way."""
    return any(".attention.attention.query." in k for k in keys)


def to_naming_of(state: dict[str, torch.Tensor], target_keys) -> dict[str, torch.Tensor]:
    """Rename the attention keys of ``state`` (either scheme) into the scheme ``target_keys`` use."""
    legacy = uses_legacy_attention_names(target_keys)
    out = {}
    for k, v in state.items():
        for old, new in _ATTN_LEGACY_TO_CURRENT:
            k = k.replace(new, old) if legacy else k.replace(old, new)
        out[k] = v
    return out


def _head_key(k: str) -> str | None:
    for pattern, template in _DAV2_HEAD:
        m = pattern.match(k)
        if m:
            g = m.groups()
            if "{0-1}" in template:
                template = template.replace("{0-1}", str(int(g[0]) - 1))
            if "{4-0}" in template:
                template = template.replace("{4-0}", str(4 - int(g[0])))
            return template.format(*g)
    return None


def depth_anything_encoder_names(num_layers: int) -> list[str]:
    """Every key of an original Depth-Anything-V2 ViT encoder with ``num_layers`` blocks (``pretrained.*``)."""
    return list(_DAV2_TOP) + [f"pretrained.blocks.{i}.{part}" for i in range(int(num_layers))
                              for part in (*_DAV2_BLOCK_PARTS, "attn.qkv.weight", "attn.qkv.bias")]


def map_depth_anything_keys(state: dict[str, torch.Tensor], path: Path, with_head: bool = False
                            ) -> dict[str, torch.Tensor]:
    """Original Depth-Anything-V2 keys (``pretrained.*``, ``depth_head.*``) -> transformers keys (5.x names).

    ``pretrained.blocks.i.attn.qkv.{weight,bias}`` (3C, C) is split into ``q_proj``/``k_proj``/``v_proj``.
    ``with_head=False``: the ``Dinov2Model`` encoder only (``depth_head.*`` dropped). ``with_head=True``: a whole
    ``DepthAnythingForDepthEstimation`` (encoder under ``backbone.``, the DPT decoder as ``neck.*`` / ``head.*``).
    Any other key is reported as unexpected.
    """
    out: dict[str, torch.Tensor] = {}
    unknown = []
    pre = "backbone." if with_head else ""
    for k, v in state.items():
        if k.startswith("depth_head."):
            if with_head:
                hk = _head_key(k)
                if hk is None:
                    unknown.append(k)
                else:
                    out[hk] = v
            continue
        if k in _DAV2_TOP:
            out[pre + _DAV2_TOP[k]] = v
            continue
        m = _DAV2_BLOCK.match(k)
        if m:
            i, rest = m.group(1), m.group(2)
            base = f"{pre}encoder.layer.{i}."
            if rest in ("attn.qkv.weight", "attn.qkv.bias"):
                kind = rest.rsplit(".", 1)[1]
                q, kk, vv = torch.chunk(v, 3, dim=0)
                out[base + f"attention.q_proj.{kind}"] = q.clone()
                out[base + f"attention.k_proj.{kind}"] = kk.clone()
                out[base + f"attention.v_proj.{kind}"] = vv.clone()
                continue
            if rest in _DAV2_BLOCK_PARTS:
                out[base + _DAV2_BLOCK_PARTS[rest]] = v
                continue
        unknown.append(k)
    if unknown:
        raise WeightsError(
            f"{path}: keys that are not part of a Depth-Anything-V2 ViT checkpoint: [{_summarise(unknown)}]; "
            "pass an original Depth-Anything-V2 .pth (depth_anything_v2_vits.pth, "
            "depth_anything_v2_metric_hypersim_vitb.pth) or a transformers Dinov2/DepthAnything folder"
        )
    mk = pre + "embeddings.mask_token"
    if mk in out and out[mk].ndim == 3:
        out[mk] = out[mk].reshape(1, -1)
    return out


def _map_transformers_keys(state: dict[str, torch.Tensor], path: Path) -> dict[str, torch.Tensor]:
    """A transformers Dinov2Model / DepthAnythingForDepthEstimation state dict -> Dinov2Model keys (5.x names)."""
    has_backbone = any(k.startswith("backbone.") for k in state)
    out = {}
    for k, v in state.items():
        if has_backbone:
            if not k.startswith("backbone."):
                continue  # the DPT neck / head of DepthAnythingForDepthEstimation
            k = k[len("backbone."):]
        out[k] = v
    return to_naming_of(out, ())


def read_depth_state(path: str | Path) -> tuple[dict[str, torch.Tensor], Path]:
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.safetensors"))
        if not files:
            raise WeightsError(f"{path}: a folder without *.safetensors files; pass a transformers model folder")
        state: dict[str, torch.Tensor] = {}
        for f in files:
            state.update(_read_tensor_file(f))
        return _map_transformers_keys(state, path), path
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such depth-encoder weight file or folder (--weights-depth)")
    state = _read_tensor_file(path)
    if any(k.startswith("pretrained.") for k in state):
        return map_depth_anything_keys(state, path), path
    return _map_transformers_keys(state, path), path


def load_depth_weights(encoder: nn.Module, path: str | Path) -> str:
    """Load Depth-Anything-V2 / DINOv2 encoder weights into a transformers Dinov2Model strictly; returns sha256."""
    p = Path(path)
    state, p = read_depth_state(p)
    if p.is_dir():
        h = hashlib.sha256()
        for f in sorted(p.glob("*.safetensors")):
            h.update(sha256_of(f).encode())
        digest = h.hexdigest()
    else:
        digest = sha256_of(p)
    state = to_naming_of(state, encoder.state_dict().keys())
    load_strict(encoder, state, p, "DINOv2 depth encoder (Depth-Anything-V2 ViT)")
    return digest


def warn_random_init(what: str, flag: str) -> None:
    warnings.warn(
        f"{what}: no weight file given ({flag}); starting from random initialisation", UserWarning, stacklevel=2
    )


def describe(path: str | Path, digest: str) -> str:
    return json.dumps({"file": str(path), "sha256": digest})


def unmap_depth_anything_keys(state: dict[str, torch.Tensor], path: Path | str = "") -> dict[str, torch.Tensor]:
    """transformers ``Dinov2Model`` keys (either attention naming) -> Depth-Anything-V2's ``pretrained.*`` keys.

    The inverse of :func:`map_depth_anything_keys` for the encoder: ``q_proj``/``k_proj``/``v_proj`` are
    concatenated back into ``attn.qkv`` (rows in q, k, v order), so mapping there and back gives the same bits.
    A key outside the encoder's layout is an error naming it.
    """
    state = to_naming_of(state, ())  # 5.x names
    top = {v: k for k, v in _DAV2_TOP.items()}
    parts = {v: k for k, v in _DAV2_BLOCK_PARTS.items()}
    block = re.compile(r"^encoder\.layer\.(\d+)\.(.+)$")
    out: dict[str, torch.Tensor] = {}
    qkv: dict[tuple[str, str], dict[str, torch.Tensor]] = {}
    unknown = []
    for k, v in state.items():
        if k in top:
            out[top[k]] = v
            continue
        m = block.match(k)
        if m:
            i, rest = m.group(1), m.group(2)
            q = re.match(r"^attention\.([qkv])_proj\.(weight|bias)$", rest)
            if q:
                qkv.setdefault((i, q.group(2)), {})[q.group(1)] = v
                continue
            if rest in parts:
                out[f"pretrained.blocks.{i}.{parts[rest]}"] = v
                continue
        unknown.append(k)
    for (i, kind), pieces in qkv.items():
        if set(pieces) != {"q", "k", "v"}:
            unknown.extend(f"encoder.layer.{i}.attention.{n}_proj.{kind}" for n in pieces)
            continue
        out[f"pretrained.blocks.{i}.attn.qkv.{kind}"] = torch.cat([pieces["q"], pieces["k"], pieces["v"]], dim=0)
    if unknown:
        raise WeightsError(f"{path}: depth-encoder tensors outside the DINOv2 encoder layout (or a q/k/v projection "
                           f"without its siblings): [{_summarise(unknown)}]")
    return out
