"""MetricNet architecture at the paper configuration (shapes only) and the inference helper."""

import torch

from metricnet_data.models.metricnet.model import (
    MetricNet,
    MetricNetConfig,
    WaypointEncoder,
    renormalise_mean_step_torch,
    scale_trajectories,
)

TINY = {
    "image_size": 32, "d_model": 32, "num_layers": 1, "num_heads": 2, "ff_dim": 64,
    "effnet": {"width_coefficient": 0.25, "depth_coefficient": 0.25},
    "depth": {"hidden_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2, "patch_size": 16,
              "pretrain_image_size": 32, "mlp_ratio": 2},
}


def test_paper_config_token_count_and_output_shape():
    cfg = MetricNetConfig()
    assert (cfg.image_tokens, cfg.depth_tokens, cfg.num_tokens) == (49, 256, 307)
    torch.manual_seed(0)
    model = MetricNet(cfg).eval()
    assert model.image_encoder._conv_head.out_channels == 1280
    assert model.waypoint_encoder.flat_dim == 256
    assert not any(p.requires_grad for p in model.depth_encoder.parameters())  # frozen by default
    assert len(model.transformer.layers) == 3
    layer = model.transformer.layers[0]
    assert layer.self_attn.num_heads == 6 and layer.linear1.out_features == 1536 and layer.self_attn.embed_dim == 384
    images, wps = torch.randn(2, 3, 224, 224), torch.randn(2, 8, 2)
    with torch.no_grad():
        frame = model.frame_tokens(images)
        assert frame.shape == (2, 49 + 256, 384)
        assert model.tokens(frame, wps).shape == (2, 307, 384)
        assert model.forward_tokens(frame, wps).shape == (2,)


def test_waypoint_encoder_layers():
    enc = WaypointEncoder(8, 384)
    convs = [m for m in enc.net if isinstance(m, torch.nn.Conv1d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [(2, 64, 3, 2), (64, 128, 3, 2)]
    assert enc.out[0].in_features == 256 and enc.out[0].out_features == 384
    assert enc(torch.randn(4, 8, 2)).shape == (4, 384)


def test_trainable_depth_encoder_is_configurable():
    m = MetricNet(dict(TINY, depth=dict(TINY["depth"], frozen=False)))
    assert all(p.requires_grad for p in m.depth_encoder.parameters())
    m.train()
    assert m.depth_encoder.training


def test_loss_is_lambda_times_mse_in_millimetres():
    m = MetricNet(TINY)
    pred_mm = torch.tensor([100.0, 300.0])
    phi_m = torch.tensor([0.2, 0.3])
    assert torch.isclose(m.loss(pred_mm, phi_m), torch.tensor(1e-3 * (100.0**2 + 0.0) / 2))


def test_log_losses_are_scale_relative_and_the_head_predicts_log_phi():
    import math

    import pytest

    pred_mm = torch.tensor([100.0, 300.0])
    phi_m = torch.tensor([0.2, 0.3])
    for loss, want in [("log_mse", (math.log(0.5) ** 2 + 0.0) / 2), ("log_l1", (abs(math.log(0.5)) + 0.0) / 2)]:
        m = MetricNet(dict(TINY, loss=loss))
        assert torch.isclose(m.loss(pred_mm, phi_m), torch.tensor(want))
        m.set_output_bias_mm(250.0)  # the head starts at the training mean: exp(bias) mm
        assert math.isclose(float(m.head[-1].bias), math.log(250.0), rel_tol=1e-6)
    with pytest.raises(ValueError, match="log_l1"):
        MetricNetConfig.from_dict(dict(TINY, loss="l2"))


def test_scale_trajectories_renormalises_any_mean_step():
    torch.manual_seed(0)
    m = MetricNet(TINY).eval()
    frame = torch.randn(1, 3, 32, 32)
    wp = torch.cumsum(torch.rand(3, 8, 2) + 0.1, dim=1)
    unit, phi = renormalise_mean_step_torch(wp)
    assert torch.allclose(renormalise_mean_step_torch(unit)[1], torch.ones(3))
    a = scale_trajectories(m, frame, wp)
    b = scale_trajectories(m, frame, wp * 7.5)  # the same trajectories at another (wrong) scale
    assert a.shape == (3, 8, 2)
    assert torch.allclose(a, b, atol=1e-5)
    phi_m = m(frame, unit).detach() / 1000.0
    assert torch.allclose(a, unit * phi_m[:, None, None], atol=1e-6)
