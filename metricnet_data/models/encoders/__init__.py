"""Image and depth encoders: EfficientNet-B0 and DINOv2 built from configuration (``backbones``), the pretrained
EfficientNet-Lite0 that installs with the package (``lite0``), the recipe's encoder choice (``image_encoders``), the
frozen encoder of a feature cache (``frame_encoder``) and Depth-Anything for FlowNav's depth token (``depth``)."""
