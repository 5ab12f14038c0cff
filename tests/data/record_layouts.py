"""How the released-checkpoint manifests in this folder were recorded (run once; the tests only read the JSON).

    PYTHONPATH=. python tests/data/record_layouts.py

The layouts are read from the original code (no checkpoint is downloadable here):

* NoMaD, ``nomad.pth``: robodhruv/visualnav-transformer @ dca79815 (train/train.py builds ``NoMaD(vision_encoder=
  NoMaD_ViNT(...), noise_pred_net=ConditionalUnet1D(...), dist_pred_net=DenseNetwork(256))`` from
  train/config/nomad.yaml; train_eval_loop.py saves ``model.state_dict()``), with diffusion_policy's
  ConditionalUnet1D (real-stanford/diffusion_policy @ 5ba07ac6). The EfficientNet-B0 parameter names and shapes
  come from efficientnet-pytorch itself (the library the original builds them with), its BatchNorms replaced by
  GroupNorms (weight and bias, no running statistics) as ``replace_bn_with_gn`` does.
* MetricNet, ``latest.pth``: utn-air/metricnet @ 6feb0a72 (metricnet/models/metricnet/{metricnet,utils}.py with
  metricnet/config/metricnet.yaml: d_model 384, 1 conv and 3 linear residual blocks; train.py wraps the model in
  ``torch.compile``, so every key carries ``_orig_mod.``); DINOv2 ViT-S/14 as Depth-Anything-V2's ``DINOv2("vits")``
  builds it (DepthAnything/Depth-Anything-V2 @ a561b849: img_size 518, layer scale, no registers, no chunks).
* FlowNav (the MetricNet benchmark's NoMaD_ViNT with ``depth.include_depth_encoding: True``,
  metricnet/config/flownav.yaml): the NoMaD layout plus ``depth_encoder.*`` (DINOv2 ViT-S) and
  ``compress_depth_enc`` (AdaptiveAvgPool1d(64), Flatten, Linear(384 * 64, 256)), positions for 7 tokens.

Only names, shapes and dtypes are written; no code of those projects is reproduced.
"""

from __future__ import annotations

import json
from pathlib import Path

HERE = Path(__file__).parent
F32 = "float32"


def _efficientnet(prefix: str, in_channels: int, groupnorm: bool, num_classes: int = 1000) -> dict:
    from efficientnet_pytorch import EfficientNet

    net = EfficientNet.from_name("efficientnet-b0", in_channels=in_channels, num_classes=num_classes)
    out = {}
    for k, v in net.state_dict().items():
        if groupnorm and (k.endswith("running_mean") or k.endswith("running_var") or k.endswith("num_batches_tracked")):
            continue
        out[prefix + k] = [list(v.shape), str(v.dtype).replace("torch.", "")]
    return out


def _linear(out: dict, name: str, o: int, i: int, bias: bool = True) -> None:
    out[f"{name}.weight"] = [[o, i], F32]
    if bias:
        out[f"{name}.bias"] = [[o], F32]


def _vec(out: dict, name: str, n: int, keys=("weight", "bias")) -> None:
    for k in keys:
        out[f"{name}.{k}"] = [[n], F32]


def _conv(out: dict, name: str, o: int, i: int, *k: int, bias: bool = True) -> None:
    out[f"{name}.weight"] = [[o, i, *k], F32]
    if bias:
        out[f"{name}.bias"] = [[o], F32]


def _bn(out: dict, name: str, n: int) -> None:
    _vec(out, name, n, ("weight", "bias", "running_mean", "running_var"))
    out[f"{name}.num_batches_tracked"] = [[], "int64"]


def _encoder_layer(out: dict, name: str, d: int, ff: int) -> None:
    out[f"{name}.self_attn.in_proj_weight"] = [[3 * d, d], F32]
    out[f"{name}.self_attn.in_proj_bias"] = [[3 * d], F32]
    _linear(out, f"{name}.self_attn.out_proj", d, d)
    _linear(out, f"{name}.linear1", ff, d)
    _linear(out, f"{name}.linear2", d, ff)
    _vec(out, f"{name}.norm1", d)
    _vec(out, f"{name}.norm2", d)


def _unet(out: dict, p: str, input_dim=2, cond=256, dsed=256, down=(64, 128, 256), k=3, scale=False) -> None:
    _linear(out, f"{p}diffusion_step_encoder.1", dsed * 4, dsed)
    _linear(out, f"{p}diffusion_step_encoder.3", dsed, dsed * 4)
    total = dsed + cond

    def res(name, cin, cout):
        _conv(out, f"{name}.blocks.0.block.0", cout, cin, k)
        _vec(out, f"{name}.blocks.0.block.1", cout)
        _conv(out, f"{name}.blocks.1.block.0", cout, cout, k)
        _vec(out, f"{name}.blocks.1.block.1", cout)
        _linear(out, f"{name}.cond_encoder.1", cout * (2 if scale else 1), total)
        if cin != cout:
            _conv(out, f"{name}.residual_conv", cout, cin, 1)

    dims = [input_dim, *down]
    pairs = list(zip(dims[:-1], dims[1:]))
    for i, (a, b) in enumerate(pairs):
        res(f"{p}down_modules.{i}.0", a, b)
        res(f"{p}down_modules.{i}.1", b, b)
        if i < len(pairs) - 1:
            _conv(out, f"{p}down_modules.{i}.2.conv", b, b, 3)
    res(f"{p}mid_modules.0", down[-1], down[-1])
    res(f"{p}mid_modules.1", down[-1], down[-1])
    for i, (a, b) in enumerate(reversed(pairs[1:])):
        res(f"{p}up_modules.{i}.0", b * 2, a)
        res(f"{p}up_modules.{i}.1", a, a)
        out[f"{p}up_modules.{i}.2.conv.weight"] = [[a, a, 4], F32]  # ConvTranspose1d: (in, out, k)
        out[f"{p}up_modules.{i}.2.conv.bias"] = [[a], F32]
    _conv(out, f"{p}final_conv.0.block.0", down[0], down[0], k)
    _vec(out, f"{p}final_conv.0.block.1", down[0])
    _conv(out, f"{p}final_conv.1", input_dim, down[0], 1)


def _dinov2_vits(out: dict, p: str, d=384, depth=12, patch=14, grid=37) -> None:
    out[f"{p}cls_token"] = [[1, 1, d], F32]
    out[f"{p}pos_embed"] = [[1, 1 + grid * grid, d], F32]
    out[f"{p}mask_token"] = [[1, d], F32]
    _conv(out, f"{p}patch_embed.proj", d, 3, patch, patch)
    for i in range(depth):
        b = f"{p}blocks.{i}"
        _vec(out, f"{b}.norm1", d)
        _linear(out, f"{b}.attn.qkv", 3 * d, d)
        _linear(out, f"{b}.attn.proj", d, d)
        out[f"{b}.ls1.gamma"] = [[d], F32]
        _vec(out, f"{b}.norm2", d)
        _linear(out, f"{b}.mlp.fc1", 4 * d, d)
        _linear(out, f"{b}.mlp.fc2", d, 4 * d)
        out[f"{b}.ls2.gamma"] = [[d], F32]
    _vec(out, f"{p}norm", d)


def _nomad_vision(out: dict, context_size=3, e=256, layers=4, ff=4, depth=False) -> None:
    v = "vision_encoder."
    out.update(_efficientnet(v + "obs_encoder.", 3, groupnorm=True))
    out.update(_efficientnet(v + "goal_encoder.", 6, groupnorm=True))
    _linear(out, v + "compress_obs_enc", e, 1280)
    _linear(out, v + "compress_goal_enc", e, 1280)
    if depth:
        _dinov2_vits(out, v + "depth_encoder.")
        _linear(out, v + "compress_depth_enc.2", e, 384 * 64)
    out[v + "positional_encoding.pos_enc"] = [[1, context_size + (3 if depth else 2), e], F32]
    # the template layer handed to nn.TransformerEncoder stays registered as vision_encoder.sa_layer
    _encoder_layer(out, v + "sa_layer", e, ff * e)
    for i in range(layers):
        _encoder_layer(out, f"{v}sa_encoder.layers.{i}", e, ff * e)


def _dist_head(out: dict, e=256) -> None:
    _linear(out, "dist_pred_net.network.0", e // 4, e)
    _linear(out, "dist_pred_net.network.2", e // 16, e // 4)
    _linear(out, "dist_pred_net.network.4", 1, e // 16)


NOMAD_SOURCE = {
    "repository": "robodhruv/visualnav-transformer",
    "commit": "dca79815b704e5aa9c6bdc3082351f9e3b2848c2",
    "files": ["train/train.py", "train/config/nomad.yaml", "train/vint_train/models/nomad/nomad.py",
              "train/vint_train/models/nomad/nomad_vint.py", "train/vint_train/training/train_eval_loop.py",
              "train/vint_train/data/data_config.yaml", "deployment/src/utils.py"],
    "unet": {"repository": "real-stanford/diffusion_policy", "commit": "5ba07ac6661db573af695b419a7947ecb704690f",
             "file": "diffusion_policy/model/diffusion/conditional_unet1d.py"},
    "released_files": "nomad.pth from the README's 'Pre-Trained Models' Google Drive folder "
                      "(https://drive.google.com/drive/folders/1a9yWR2iooXFAqjQHetz263--4_2FFggg)",
}
METRICNET_SOURCE = {
    "repository": "utn-air/metricnet",
    "commit": "6feb0a726964e89e1677af23539f668cc736d4b1",
    "files": ["metricnet/models/metricnet/metricnet.py", "metricnet/models/metricnet/utils.py",
              "metricnet/config/metricnet.yaml", "train.py", "metricnet/training/loop.py",
              "metricnet/benchmark/models_utils.py", "metricnet/data/dataset.py"],
    "dinov2": {"repository": "DepthAnything/Depth-Anything-V2", "commit": "a561b849ebae10a6f5ef49e26c83cbbcd36c71bf",
               "file": "depth_anything_v2/dinov2.py"},
    "released_files": "latest.pth from https://github.com/utn-air/metricnet/releases (v1.0.0)",
}


def nomad_manifest() -> dict:
    t: dict = {}
    _nomad_vision(t)
    _unet(t, "noise_pred_net.")
    _dist_head(t)
    return {"model": "nomad", "source": NOMAD_SOURCE, "container": "torch.save(model.state_dict()): a plain "
            "OrderedDict of tensors in a .pth", "prefix": "", "tensors": dict(sorted(t.items()))}


def flownav_manifest() -> dict:
    t: dict = {}
    _nomad_vision(t, depth=True)
    _unet(t, "noise_pred_net.")
    _dist_head(t)
    src = dict(METRICNET_SOURCE, files=["metricnet/models/nomad/nomad_vint.py", "metricnet/models/nomad/nomad.py",
                                        "metricnet/config/flownav.yaml", "metricnet/benchmark/models_utils.py"],
               released_files="FlowNav checkpoints (utn-air/flownav releases) loaded by the MetricNet benchmark")
    return {"model": "flownav", "source": src, "container": "a plain state dict of tensors in a .pth", "prefix": "",
            "tensors": dict(sorted(t.items()))}


def metricnet_manifest() -> dict:
    t: dict = {}
    d, p = 384, "_orig_mod."
    _dinov2_vits(t, p + "depth_encoder.")
    for i in range(3):  # n_lin_res_blocks: 3 in metricnet.yaml
        b = f"{p}depth_project.{i}"
        _linear(t, f"{b}.in1.0", 4 * d, d, bias=False)
        _bn(t, f"{b}.in1.1.bn", 4 * d)
        _linear(t, f"{b}.in2.0", d, 4 * d, bias=False)
        _bn(t, f"{b}.in2.1.bn", d)
    w = f"{p}waypoint_encoder"
    _conv(t, f"{w}.0", 64, 2, 3)
    _bn(t, f"{w}.1", 64)
    _conv(t, f"{w}.3", 128, 64, 3)
    _bn(t, f"{w}.4", 128)
    _linear(t, f"{w}.7", d, 256)
    _bn(t, f"{w}.8", d)
    t.update(_efficientnet(p + "image_encoder.", 3, groupnorm=False, num_classes=d))
    b = f"{p}img_proj.0"
    _conv(t, f"{b}.in1", d, 1280, 1, 1, bias=False)
    _bn(t, f"{b}.in1_bn", d)
    t[f"{b}.dw.weight"] = [[d, 1, 5, 5], F32]
    _bn(t, f"{b}.dw_bn", d)
    _conv(t, f"{b}.se.1", d // 4, d, 1, 1)
    _conv(t, f"{b}.se.3", d, d // 4, 1, 1)
    _conv(t, f"{b}.out1", d, d, 1, 1, bias=False)
    _bn(t, f"{b}.out1_bn", d)
    _bn(t, f"{b}.post_bn_tokens.bn", d)
    t[f"{p}cls_token"] = [[1, 1, d], F32]
    for i in range(3):
        _encoder_layer(t, f"{p}transformer_encoder.layers.{i}", d, 4 * d)
    t[f"{p}positional_encoding.pos_enc"] = [[1, 307, d], F32]
    _vec(t, f"{p}scale_pred_net.0", d)
    _linear(t, f"{p}scale_pred_net.1", 128, d)
    _linear(t, f"{p}scale_pred_net.3", 64, 128)
    _linear(t, f"{p}scale_pred_net.5", 1, 64)
    return {"model": "scalenet", "source": METRICNET_SOURCE, "container": "torch.save(model.state_dict()) of a "
            "torch.compile'd MetricNet: a plain dict of tensors, every key prefixed '_orig_mod.'", "prefix": p,
            "tensors": dict(sorted(t.items()))}


if __name__ == "__main__":
    for name, fn in (("nomad", nomad_manifest), ("flownav", flownav_manifest), ("metricnet", metricnet_manifest)):
        m = fn()
        n = sum(1 for _ in m["tensors"])
        head = {k: v for k, v in m.items() if k != "tensors"}
        lines = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in m["tensors"].items()]
        text = json.dumps(head, indent=1)[:-2] + ',\n "tensors": {\n' + ",\n".join(lines) + "\n }\n}\n"
        json.loads(text)
        (HERE / f"release_{name}.json").write_text(text)
        print(name, n, "tensors")
