"""The image encoder a recipe names (``model.encoder``): ``effnet`` (the EfficientNet of ``model.effnet``) or
``lite0`` (:class:`lite0.Lite0Encoder`, trained from the ImageNet weights installed with the package)."""

from __future__ import annotations

from torch import nn

from .backbones import EfficientNetConfig, build_efficientnet
from .lite0 import Lite0Encoder

IMAGE_ENCODERS = ("effnet", "lite0")


def check_image_encoder(name, features=None) -> str:
    """A recipe's ``model.encoder``: ``effnet`` (the EfficientNet of the ``effnet`` block: B0 for the paper) or
    ``lite0`` (EfficientNet-Lite0 with the ImageNet weights installed with the package, trained end to end)."""
    if name not in IMAGE_ENCODERS:
        raise ValueError(f"model.encoder {name!r}: one of {', '.join(IMAGE_ENCODERS)} (effnet: the EfficientNet of "
                         "model.effnet, B0 in the paper recipes; lite0: EfficientNet-Lite0 from the installed "
                         "ImageNet weights, trained end to end)")
    if name == "lite0" and features:
        raise ValueError("model.encoder lite0 trains Lite0 on the images, model.features caches a frozen Lite0: "
                         "set one of them (drop model.features for the image path)")
    return name


def build_image_encoder(encoder: str, effnet: EfficientNetConfig, image_size: int, in_channels: int = 3) -> nn.Module:
    """The image encoder a recipe names (``check_image_encoder``); ``extract_features`` gives (B, F, h, w)."""
    if encoder == "lite0":
        return Lite0Encoder(image_size, in_channels)
    return build_efficientnet(effnet, image_size, in_channels)
