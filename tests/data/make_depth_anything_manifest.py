"""Writes depth_anything_v2_keys.json: the key layout (names and shapes) of the original Depth-Anything-V2 files.

The layout was read off the upstream model definition (DepthAnything/Depth-Anything-V2 at the commit below:
depth_anything_v2/dinov2.py, dinov2_layers/*.py, dpt.py, util/blocks.py; metric_depth/ has the same modules) and is
written out here by hand, not by running upstream code:

* encoder ``pretrained.*``: DINOv2 ViT/14 at 518 px (37 x 37 patches + class token), layer scale, no registers,
  ``block_chunks=0`` (so blocks are ``blocks.{i}``), a fused ``attn.qkv`` (3C, C), ``mask_token`` (1, C);
* decoder ``depth_head.*``: DPTHead without batch norm and without class-token readout: ``projects.{i}`` 1x1 convs,
  ``resize_layers`` 0/1 transposed convs (x4, x2), 2 identity, 3 a stride-2 conv; ``scratch.layer{i}_rn`` 3x3 convs
  without bias; four ``refinenet{i}`` fusion blocks (``out_conv`` 1x1 and two residual units of two 3x3 convs);
  ``output_conv1`` (F/2, F, 3, 3) and ``output_conv2`` = [conv (32, F/2, 3, 3), ReLU, conv (1, 32, 1, 1), act].

Files: ``depth_anything_v2_vits.pth`` (relative, ViT-S: features 64, out_channels 48/96/192/384) and
``depth_anything_v2_metric_hypersim_vitb.pth`` (metric indoor, ViT-B: features 128, out_channels 96/192/384/768,
max_depth 20; the head's last activation is a Sigmoid, so the file's keys are the same as a relative ViT-B's).

Run: python tests/data/make_depth_anything_manifest.py (rewrites the JSON next to it).
"""

import json
import re
from pathlib import Path

REPO = "DepthAnything/Depth-Anything-V2"
COMMIT = "a561b849ebae10a6f5ef49e26c83cbbcd36c71bf"
VITS = {"embed_dim": 384, "depth": 12, "heads": 6}
VITB = {"embed_dim": 768, "depth": 12, "heads": 12}


def encoder_keys(embed_dim: int, depth: int, patch: int = 14, grid: int = 37) -> dict:
    c = embed_dim
    k = {
        "pretrained.cls_token": [1, 1, c],
        "pretrained.pos_embed": [1, grid * grid + 1, c],
        "pretrained.mask_token": [1, c],
        "pretrained.patch_embed.proj.weight": [c, 3, patch, patch],
        "pretrained.patch_embed.proj.bias": [c],
    }
    for i in range(depth):
        b = f"pretrained.blocks.{i}."
        k.update({
            b + "norm1.weight": [c], b + "norm1.bias": [c],
            b + "attn.qkv.weight": [3 * c, c], b + "attn.qkv.bias": [3 * c],
            b + "attn.proj.weight": [c, c], b + "attn.proj.bias": [c],
            b + "ls1.gamma": [c],
            b + "norm2.weight": [c], b + "norm2.bias": [c],
            b + "mlp.fc1.weight": [4 * c, c], b + "mlp.fc1.bias": [4 * c],
            b + "mlp.fc2.weight": [c, 4 * c], b + "mlp.fc2.bias": [c],
            b + "ls2.gamma": [c],
        })
    k["pretrained.norm.weight"] = [c]
    k["pretrained.norm.bias"] = [c]
    return k


def head_keys(embed_dim: int, features: int, out_channels: list) -> dict:
    f, oc = features, out_channels
    h = "depth_head."
    k = {}
    for i, o in enumerate(oc):
        k[h + f"projects.{i}.weight"] = [o, embed_dim, 1, 1]
        k[h + f"projects.{i}.bias"] = [o]
    k[h + "resize_layers.0.weight"] = [oc[0], oc[0], 4, 4]  # ConvTranspose2d: (in, out, kh, kw)
    k[h + "resize_layers.0.bias"] = [oc[0]]
    k[h + "resize_layers.1.weight"] = [oc[1], oc[1], 2, 2]
    k[h + "resize_layers.1.bias"] = [oc[1]]
    k[h + "resize_layers.3.weight"] = [oc[3], oc[3], 3, 3]
    k[h + "resize_layers.3.bias"] = [oc[3]]
    for i, o in enumerate(oc):
        k[h + f"scratch.layer{i + 1}_rn.weight"] = [f, o, 3, 3]
    for r in range(1, 5):
        b = h + f"scratch.refinenet{r}."
        k[b + "out_conv.weight"] = [f, f, 1, 1]
        k[b + "out_conv.bias"] = [f]
        for unit in ("resConfUnit1", "resConfUnit2"):
            for conv in ("conv1", "conv2"):
                k[b + f"{unit}.{conv}.weight"] = [f, f, 3, 3]
                k[b + f"{unit}.{conv}.bias"] = [f]
    k[h + "scratch.output_conv1.weight"] = [f // 2, f, 3, 3]
    k[h + "scratch.output_conv1.bias"] = [f // 2]
    k[h + "scratch.output_conv2.0.weight"] = [32, f // 2, 3, 3]
    k[h + "scratch.output_conv2.0.bias"] = [32]
    k[h + "scratch.output_conv2.2.weight"] = [1, 32, 1, 1]
    k[h + "scratch.output_conv2.2.bias"] = [1]
    return k


def main() -> None:
    files = {
        "depth_anything_v2_vits.pth": {
            "kind": "relative", "encoder": "vits", **VITS, "features": 64, "out_channels": [48, 96, 192, 384],
            "intermediate_layer_idx": [2, 5, 8, 11],
        },
        "depth_anything_v2_metric_hypersim_vitb.pth": {
            "kind": "metric", "encoder": "vitb", **VITB, "features": 128, "out_channels": [96, 192, 384, 768],
            "intermediate_layer_idx": [2, 5, 8, 11], "max_depth": 20.0,
        },
    }
    out = {"source": {"repo": REPO, "commit": COMMIT,
                      "read_from": ["depth_anything_v2/dinov2.py", "depth_anything_v2/dinov2_layers/",
                                    "depth_anything_v2/dpt.py", "depth_anything_v2/util/blocks.py",
                                    "metric_depth/depth_anything_v2/dpt.py", "metric_depth/run.py"]},
           "files": {}}
    for name, meta in files.items():
        keys = encoder_keys(meta["embed_dim"], meta["depth"])
        keys.update(head_keys(meta["embed_dim"], meta["features"], meta["out_channels"]))
        out["files"][name] = {**meta, "keys": keys}
    path = Path(__file__).with_name("depth_anything_v2_keys.json")
    text = json.dumps(out, indent=1)
    text = re.sub(r"\[\s+([^\[\]]*?)\s+\]", lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text)
    path.write_text(text + "\n")
    print(path, {n: len(v["keys"]) for n, v in out["files"].items()})


if __name__ == "__main__":
    main()
