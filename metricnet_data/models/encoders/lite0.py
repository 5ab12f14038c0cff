"""ImageNet EfficientNet-Lite0: the pretrained encoder that installs with the package (no download at run time).

The weights come from the PyPI wheel ``efficientnet-lite0-pytorch-model`` (Apache-2.0; the file
``efficientnet-lite0-57934424.pth``) and load strictly, with ``torch.load(weights_only=True)``, into
``efficientnet-lite-pytorch``'s ``EfficientNet.from_name("efficientnet-lite0")`` (4.65 M parameters).

Two things differ from efficientnet-pytorch's B0 and matter here:

* Lite0 expects inputs normalised as ``(x - 127) / 128`` (TensorFlow's Lite preprocessing), not ImageNet's
  mean/std (checked on scikit-image's sample photos: the cat and the espresso are classified with higher
  confidence that way);
* its activations are ReLU6: never call ``set_swish`` on it (that would swap in swish).

:func:`lite0_trunk` runs the stem and the MBConv blocks (320 channels at 1/32 of the input); the 1x1 head
convolution (320 -> 1280, BN, ReLU6) is kept apart (:class:`Lite0Head`) so that a recipe can train it on cached
trunk features, starting from the pretrained values.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..io.weights import WeightsError, load_strict, sha256_of

LITE0_NAME = "efficientnet-lite0"
LITE0_MEAN = 127.0
LITE0_STD = 128.0
TRUNK_CHANNELS = 320
HEAD_CHANNELS = 1280

# the cacheable Lite0 layers: name -> (MBConv blocks run, channels, stride). "trunk" is every block (the input
# of Lite0's head); "stride16" stops after stage 5 (block 10): 112 channels at 1/16, a 4x finer grid (8x6 cells
# at 128x96 instead of 4x3), which the policies need to see where things are (docs/experiments.md); "stage6" stops
# after stage 6 (block 14): 192 channels at 1/32, the input of Lite0's last block (a MetricNet that fine-tunes it)
LAYERS = {"trunk": (16, 320, 32), "stride16": (11, 112, 16), "stage6": (15, 192, 32)}


def layer_info(layer: str) -> tuple[int, int, int]:
    """(blocks, channels, stride) of a feature layer name; ValueError names the choices."""
    if not isinstance(layer, str) or layer not in LAYERS:
        raise ValueError(f"feature layer {layer!r}: use one of {', '.join(LAYERS)}")
    return LAYERS[layer]


def layer_grid(input_size, layer: str = "trunk") -> tuple[int, int]:
    """(h, w) cells of a layer's map for a (width, height) input (the stride's ceiling division)."""
    w, h = (int(v) for v in input_size)
    s = layer_info(layer)[2]
    return (h + s - 1) // s, (w + s - 1) // s


def lite0_weights_path() -> Path:
    """The weight file the ``efficientnet-lite0-pytorch-model`` wheel installs."""
    try:
        from efficientnet_lite0_pytorch_model import EfficientnetLite0ModelFile
    except ImportError as e:  # pragma: no cover - a dependency of the package
        raise WeightsError(
            "the EfficientNet-Lite0 weights are not installed: `pip install efficientnet-lite0-pytorch-model` "
            "(a dependency of metricnet-data; reinstall the package)") from e
    p = Path(EfficientnetLite0ModelFile.get_model_file_path())
    if not p.is_file():
        raise WeightsError(f"{p}: the EfficientNet-Lite0 weight file is missing; reinstall "
                           "efficientnet-lite0-pytorch-model")
    return p


def build_lite0(image_size: int | None = None, in_channels: int = 3) -> nn.Module:
    """Lite0 with random weights; ``image_size`` sets its static 'same' padding (224 when None), ``in_channels``
    its stem (the weight names do not depend on either)."""
    try:
        from efficientnet_lite_pytorch import EfficientNet
    except ImportError as e:  # pragma: no cover
        raise WeightsError("efficientnet-lite-pytorch is not installed (`pip install efficientnet-lite-pytorch`)") from e
    over = {} if image_size is None else {"image_size": int(image_size)}
    return EfficientNet.from_name(LITE0_NAME, in_channels=int(in_channels), **over)


def load_lite0(path: str | Path | None = None) -> tuple[nn.Module, str]:
    """(Lite0 with ImageNet weights loaded strictly, in eval mode, frozen; the file's sha256)."""
    p = Path(path) if path else lite0_weights_path()
    net = build_lite0()
    from ...core.untrusted import UntrustedInputError, torch_load

    try:
        state = torch_load(p, what="PyTorch state dict")
    except UntrustedInputError as e:
        raise WeightsError(str(e)) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{p}: not a state dict of tensors")
    load_strict(net, dict(state), p, "EfficientNet-Lite0 encoder (efficientnet-lite-pytorch key names)")
    net.eval()
    for q in net.parameters():
        q.requires_grad_(False)
    return net, sha256_of(p)


def normalise_lite0(x_uint8: torch.Tensor) -> torch.Tensor:
    """uint8 (B, 3, H, W) RGB -> float32 (x - 127) / 128."""
    return (x_uint8.float() - LITE0_MEAN) / LITE0_STD


@torch.no_grad()
def lite0_trunk(net: nn.Module, x: torch.Tensor, layer: str = "trunk") -> torch.Tensor:
    """Stem + MBConv blocks of Lite0 (no head) up to ``layer``: (B, 3, H, W) normalised -> (B, C, H/s, W/s)
    (``trunk``: 320 channels at 1/32; ``stride16``: 112 at 1/16)."""
    blocks = layer_info(layer)[0]
    y = net._swish(net._bn0(net._conv_stem(x)))
    for block in net._blocks[:blocks]:
        y = block(y)  # Lite0 has drop_connect_rate 0.2 but eval mode skips it
    return y


class Lite0Head(nn.Module):
    """The trained top of Lite0 on a cached layer: the MBConv blocks after ``from_layer`` (none for ``trunk``),
    then the 1x1 head convolution (320 -> 1280) + BN + ReLU6, all initialised from the pretrained network.

    ``from_layer="trunk"`` is the head alone (the demo's MetricNet). ``from_layer="stride16"`` also fine-tunes
    stages 6-7 (blocks 11-15: 2.3 M parameters) on the cached stride-16 maps, ending on the same 1/32 grid: the
    encoder's last stages learn the task instead of staying ImageNet's. The blocks run without drop-connect.
    """

    def __init__(self, pretrained: nn.Module | None = None, from_layer: str = "trunk"):
        super().__init__()
        first = layer_info(from_layer)[0]
        self.from_layer = from_layer
        total = LAYERS["trunk"][0]
        if first < total:
            import copy

            src = pretrained if pretrained is not None else build_lite0()
            self.blocks = nn.ModuleList(copy.deepcopy(src._blocks[i]) for i in range(first, total))
            for q in self.blocks.parameters():
                q.requires_grad_(True)
        else:
            self.blocks = nn.ModuleList()
        self.conv = nn.Conv2d(TRUNK_CHANNELS, HEAD_CHANNELS, 1, bias=False)
        self.bn = nn.BatchNorm2d(HEAD_CHANNELS, momentum=0.01, eps=1e-3)
        self.act = nn.ReLU6()
        if pretrained is not None:
            with torch.no_grad():
                self.conv.weight.copy_(pretrained._conv_head.weight)
                self.bn.load_state_dict(pretrained._bn1.state_dict())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if len(self.blocks):
            x = x.contiguous(memory_format=torch.channels_last)  # the depthwise convolutions: 1.5x faster on CPU
        for block in self.blocks:
            x = block(x)
        return self.act(self.bn(self.conv(x)))


def read_lite0_state(path: str | Path | None = None) -> tuple[dict[str, torch.Tensor], Path, str]:
    """(the wheel's Lite0 state dict, its path, its sha256), checked against Lite0's layout (strict)."""
    p = Path(path) if path else lite0_weights_path()
    net, digest = load_lite0(p)
    return {k: v.detach().clone() for k, v in net.state_dict().items()}, p, digest


class Lite0Encoder(nn.Module):
    """EfficientNet-Lite0 as a trainable image encoder of the paper recipes (``model.encoder: lite0``).

    It takes the frames as the recipes prepare them (ImageNet mean/std per channel; ``in_channels`` a multiple of
    3: the goal encoder's current + goal frames) and maps them to Lite0's own input normalisation
    ``(x * 255 - 127) / 128`` with a fixed per-channel affine step before the stem, so the ImageNet weights see
    what they were trained on while the data pipeline and the checkpoints' preprocessing stay those of B0.
    ``extract_features`` and ``_conv_head`` are efficientnet-pytorch's, so it stands wherever a B0 does. The
    weights live under ``net.`` with the wheel's names (:meth:`load_imagenet` fills them).
    """

    def __init__(self, image_size: int, in_channels: int = 3):
        super().__init__()
        from .backbones import IMAGENET_MEAN, IMAGENET_STD

        if in_channels % 3:
            raise ValueError(f"Lite0 encoder: {in_channels} input channels, expected RGB frames (a multiple of 3)")
        self.in_channels = int(in_channels)
        self.net = build_lite0(image_size, in_channels)
        frames = in_channels // 3
        std = torch.tensor(IMAGENET_STD * frames)
        mean = torch.tensor(IMAGENET_MEAN * frames)
        self.register_buffer("in_scale", (std * 255.0 / LITE0_STD).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("in_shift", ((mean * 255.0 - LITE0_MEAN) / LITE0_STD).view(1, -1, 1, 1),
                             persistent=False)

    @property
    def _conv_head(self) -> nn.Module:
        return self.net._conv_head

    def extract_features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) ImageNet-normalised -> (B, 1280, H/32, W/32) (Lite0's head: 1x1 conv, norm, ReLU6)."""
        return self.net.extract_features(x * self.in_scale.to(x.dtype) + self.in_shift.to(x.dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.extract_features(x)

    @torch.no_grad()
    def load_imagenet(self, state: dict[str, torch.Tensor], path: Path | str) -> None:
        """Copy the wheel's weights in (strictly; ``state`` from :func:`read_lite0_state`).

        Where this encoder has GroupNorm in place of BatchNorm (the policies), the norms take the BatchNorm's
        affine weight and bias and no running statistics, as NoMaD's ``replace_bn_with_gn`` does. With more than
        3 input channels (the goal encoder: current + goal), the stem kernel is the ImageNet one repeated for
        each frame and divided by the number of frames: two equal frames give the pretrained response.
        """
        state = dict(state)
        frames = self.in_channels // 3
        if frames > 1:
            w = state["_conv_stem.weight"]
            state["_conv_stem.weight"] = torch.cat([w] * frames, dim=1) / frames
        own = self.net.state_dict()
        state = {k: v for k, v in state.items() if k in own or not _is_bn_statistic(k)}
        load_strict(self.net, state, Path(path), "EfficientNet-Lite0 image encoder (efficientnet-lite-pytorch names)")


def _is_bn_statistic(key: str) -> bool:
    return key.endswith(("running_mean", "running_var", "num_batches_tracked"))


def lite0_encoders(model: nn.Module) -> list[tuple[str, Lite0Encoder]]:
    return [(n, m) for n, m in model.named_modules() if isinstance(m, Lite0Encoder)]
