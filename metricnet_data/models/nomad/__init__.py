"""The NoMaD family of policies: NoMaD (``model``, DDPM), FlowNav (``flownav``, flow matching plus a depth token),
their cached-feature variants (``feature_policy``) and the conditional 1-D U-Net both denoise with (``unet1d``)."""
