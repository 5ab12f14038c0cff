"""NoMaD / FlowNav building blocks and the sampling API (load_policy / load_metricnet)."""

import numpy as np
import pytest
import torch

from metricnet_data.models import load_metricnet, load_policy
from metricnet_data.models.nomad.model import DeltaNormaliser, NoMaD, PolicyConfig
from metricnet_data.models.nomad.flownav import FlowNav
from metricnet_data.models.nomad.unet1d import ConditionalUnet1D
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.loop import train
from toy_data import ToyPolicyDataset, ToyScaleDataset

TINY_POLICY = {
    "image_size": 32, "encoding": 32, "num_layers": 1, "num_heads": 2, "ff_mult": 2, "down_dims": [16, 32, 64],
    "time_embed_dim": 32, "unet_groups": 4, "depth_image_size": 32,
    "effnet": {"width_coefficient": 0.25, "depth_coefficient": 0.25},
    "depth": {"hidden_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2, "patch_size": 16,
              "pretrain_image_size": 32, "mlp_ratio": 2},
}
TINY_TRAIN = {"epochs": 1, "batch_size": 16, "eval_batch_size": 16, "workers": 0}


def test_unet_shapes_and_conditioning():
    net = ConditionalUnet1D(input_dim=2, cond_dim=256, down_dims=(64, 128, 256))
    x = torch.randn(3, 8, 2)
    c = torch.randn(3, 256)
    y = net(x, torch.tensor([0, 4, 9]), c)
    assert y.shape == (3, 8, 2)
    assert not torch.allclose(y, net(x, torch.tensor([0, 4, 9]), torch.randn(3, 256)))  # FiLM uses the context
    assert not torch.allclose(y, net(x, torch.tensor([5, 5, 5]), c))  # and the step



def _unet_block_by_block(net, x, t, c):
    """ConditionalUnet1D's forward with each block applying its own FiLM Mish (the unshared form)."""
    from metricnet_data.models.nomad.unet1d import timestep_embedding

    c = torch.cat([net.time_mlp(timestep_embedding(t.float() * net.time_scale, net.time_embed_dim)), c], dim=-1)
    h, skips = x.transpose(1, 2), []
    for res1, res2, down in net.down:
        h = res2(res1(h, c), c)
        skips.append(h)
        h = down(h)
    for block in net.mid:
        h = block(h, c)
    for res1, res2, up in net.up:
        h = up(res2(res1(torch.cat([h, skips.pop()], dim=1), c), c))
    return net.final(h).transpose(1, 2)


@pytest.mark.parametrize("scale", [True, False])
def test_unet_shared_film_mish_is_the_per_block_function(scale):
    """The U-Net computes Mish(cond) once for its blocks' FiLM projections: the same outputs bit for bit as every
    block applying its own, the same gradients within rounding (autocast bf16 included)."""
    torch.manual_seed(0)
    net = ConditionalUnet1D(input_dim=2, cond_dim=16, down_dims=(16, 32, 64), time_embed_dim=16, groups=4,
                            cond_predict_scale=scale)
    x, t = torch.randn(4, 8, 2), torch.tensor([0, 3, 7, 9])
    c = torch.randn(4, 16, requires_grad=True)
    for amp in (False, True):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            y, ref = net(x, t, c), _unet_block_by_block(net, x, t, c)
        assert torch.equal(y, ref)
        g, = torch.autograd.grad(y.float().square().sum(), c)
        g_ref, = torch.autograd.grad(ref.float().square().sum(), c)
        assert torch.allclose(g, g_ref, rtol=1e-3 if amp else 1e-5, atol=1e-4 if amp else 1e-6)


def test_paper_policy_config():
    cfg = PolicyConfig()
    assert (cfg.context, cfg.encoding, cfg.num_layers, cfg.num_heads, cfg.num_steps) == (4, 256, 4, 4, 10)
    assert cfg.down_dims == (64, 128, 256) and cfg.alpha == 1e-4 and cfg.goal_mask_prob == 0.5


def test_nomad_scheduler_and_groupnorm():
    m = NoMaD(TINY_POLICY)
    s = m.scheduler.config
    assert (s.num_train_timesteps, s.beta_schedule, s.prediction_type, s.clip_sample) == (
        10, "squaredcos_cap_v2", "epsilon", True)
    assert not any(isinstance(x, torch.nn.BatchNorm2d) for x in m.encoder.modules())
    assert m.encoder.goal_encoder._conv_stem.in_channels == 6


def test_delta_normaliser_round_trip():
    n = DeltaNormaliser((-1.0, -2.0), (3.0, 2.0))
    wp = torch.cumsum(torch.rand(5, 8, 2), dim=1)
    assert torch.allclose(n.actions_to_waypoints(n.waypoints_to_actions(wp)), wp, atol=1e-5)


@pytest.mark.parametrize("cls", [NoMaD, FlowNav])
def test_losses_and_goal_masking(cls):
    torch.manual_seed(0)
    m = cls(TINY_POLICY)
    ds = ToyPolicyDataset(8, 32)
    batch = {k: torch.stack([ds[i][k] for i in range(8)]) for k in ds[0]}
    out = m.losses(batch, gen=torch.Generator().manual_seed(0))
    assert out["loss"].ndim == 0 and torch.isfinite(out["loss"])
    out["loss"].backward()
    batch["action_mask"] = torch.zeros(8)
    assert float(m.losses(batch, gen=torch.Generator().manual_seed(0))["action_loss"]) == 0.0
    # masking the goal removes it from the context
    ctx = m.context(batch["obs"], batch["goal"], torch.ones(8))
    ctx2 = m.context(batch["obs"], torch.randn_like(batch["goal"]), torch.ones(8))
    assert torch.allclose(ctx, ctx2, atol=1e-5)


@pytest.mark.parametrize("cls", [NoMaD, FlowNav])
def test_noise_draws_average_k_denoising_errors_per_context(cls, monkeypatch):
    """`model.noise_draws: k`: each sample's context is encoded once and the denoiser is trained at k noise levels;
    its error is the mean of the k; evaluation keeps one level."""
    torch.manual_seed(0)
    m1 = cls(TINY_POLICY).eval()  # eval: no dropout, so the two models compute the same context
    m4 = cls(dict(TINY_POLICY, noise_draws=4)).eval()
    m4.load_state_dict(m1.state_dict())
    ds = ToyPolicyDataset(6, 32)
    batch = {k: torch.stack([ds[i][k] for i in range(6)]) for k in ds[0]}
    seen = []
    orig = cls.generative_loss

    def spy(self, ctx, actions, gen):
        err = orig(self, ctx, actions, gen)
        seen.append((ctx.shape[0], err.detach()))
        return err

    monkeypatch.setattr(cls, "generative_loss", spy)
    out4 = m4.losses(batch, gen=torch.Generator().manual_seed(0))
    assert seen[-1][0] == 24  # 6 samples x 4 draws in one denoiser pass
    per_sample = seen[-1][1].view(6, 4).mean(1)
    mask = batch["action_mask"]
    assert torch.allclose(out4["action_loss"], (per_sample * mask).sum() / mask.sum().clamp_min(1), atol=1e-6)
    out4["loss"].backward()
    m1.losses(batch, gen=torch.Generator().manual_seed(0))
    assert seen[-1][0] == 6
    assert m4.losses(batch, gen=torch.Generator().manual_seed(0), train=False)["action_loss"].ndim == 0
    assert seen[-1][0] == 6  # evaluation draws one level, as the paper's loss
    for bad in (0, 2.5, True, 1000):
        with pytest.raises(ValueError, match="noise_draws"):
            cls(dict(TINY_POLICY, noise_draws=bad))


@pytest.mark.parametrize("cls", [NoMaD, FlowNav])
def test_aux_waypoints_adds_a_masked_l1_regression_that_trains_the_encoder(cls):
    """`model.aux_waypoints: w`: a training-only head regresses the normalised actions from the context encoding;
    its L1 error, over goal-conditioned samples with an action label only, is added with weight w. w = 0 (the
    paper) builds no head, so the paper's state dict is unchanged."""
    torch.manual_seed(0)
    m0 = cls(TINY_POLICY).eval()
    assert m0.aux_head is None and not any(k.startswith("aux_head") for k in m0.state_dict())
    m = cls(dict(TINY_POLICY, aux_waypoints=0.5)).eval()
    m.load_state_dict({**m.state_dict(), **m0.state_dict()})
    ds = ToyPolicyDataset(8, 32)
    batch = {k: torch.stack([ds[i][k] for i in range(8)]) for k in ds[0]}
    batch["action_mask"] = torch.tensor([1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0])
    out = m.losses(batch, gen=torch.Generator().manual_seed(0), train=False)  # train=False: no goal masking
    base = m0.losses(batch, gen=torch.Generator().manual_seed(0), train=False)
    ctx = m.context(batch["obs"], batch["goal"], torch.zeros(8))
    err = (m.aux_head(ctx).view(8, -1, 2) - batch["actions"]).abs().mean(dim=(1, 2))
    want = (err * batch["action_mask"]).sum() / batch["action_mask"].sum()
    assert torch.allclose(out["aux_loss"], want, atol=1e-6)
    assert torch.allclose(out["loss"], base["loss"] + 0.5 * want, atol=1e-6)
    out["loss"].backward()
    assert all(p.grad is not None for p in m.aux_head.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.encoder.parameters())
    from contextlib import nullcontext

    from metricnet_data.training.metrics import evaluate_policy

    logged = evaluate_policy(m, [batch], "cpu", 0, nullcontext)  # the test log names the term the loss includes
    assert torch.isclose(torch.tensor(logged["test_aux_loss"]), want, atol=1e-6)
    assert "test_aux_loss" not in evaluate_policy(m0, [batch], "cpu", 0, nullcontext)
    for bad in (-1.0, float("nan"), True, "1", 1e6):
        with pytest.raises(ValueError, match="aux_waypoints"):
            cls(dict(TINY_POLICY, aux_waypoints=bad))


def test_fine_tuning_may_add_or_drop_the_auxiliary_head(monkeypatch, tmp_path):
    """train.init_from: a run without the auxiliary head can start a run with one (a fresh head) and the other way
    round; every other weight still loads strictly."""
    from metricnet_data.training import finetune

    torch.manual_seed(0)
    plain, aux = NoMaD(TINY_POLICY), NoMaD(dict(TINY_POLICY, aux_waypoints=1.0))
    for src, dst in ((plain, aux), (aux, plain)):
        dst_before = {k: v.clone() for k, v in dst.state_dict().items()}
        monkeypatch.setattr(finetune.ckpt, "read_weights", lambda folder, ema=True, s=src: s.state_dict())
        monkeypatch.setattr(finetune.ckpt, "read_meta", lambda folder: finetune.ckpt.CheckpointMeta("nomad", {}, {}))
        finetune.load_init(dst, tmp_path, {})
        for k, v in dst.state_dict().items():
            want = dst_before[k] if k.startswith("aux_head.") else src.state_dict()[k]
            assert torch.equal(v, want), k
    bad = dict(plain.state_dict())
    bad.pop("dist_head.0.weight")
    monkeypatch.setattr(finetune.ckpt, "read_weights", lambda folder, ema=True: bad)
    with pytest.raises(ValueError, match="do not fit"):
        finetune.load_init(NoMaD(TINY_POLICY), tmp_path, {})


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for kind in ("nomad", "flownav"):
        cfg = resolve_config(kind, f"{kind}-tiny", {"model": TINY_POLICY, "train": TINY_TRAIN})
        train(kind, [], root / kind, cfg, datasets=(ToyPolicyDataset(32, 32), ToyPolicyDataset(16, 32, seed=1)),
              say=lambda m: None)
        out[kind] = root / kind
    cfg = resolve_config("scalenet", "scalenet-tiny", {"model": {"image_size": 32, "depth": {"pretrain_image_size": 32}},
                                                      "train": TINY_TRAIN})
    train("scalenet", [], root / "scalenet", cfg, datasets=(ToyScaleDataset(32, 32), ToyScaleDataset(16, 32, seed=1)),
          say=lambda m: None)
    out["scalenet"] = root / "scalenet"
    return out


def _frames(n=4, h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


@pytest.mark.parametrize("kind", ["nomad", "flownav"])
def test_policy_sampling_api(runs, kind):
    pol = load_policy(runs[kind])
    assert pol.kind == kind and pol.num_steps == 10
    ctx, goal = _frames(), _frames(1, seed=1)[0]
    a = pol.sample(ctx, goal, 5, generator=torch.Generator().manual_seed(3))
    b = pol.sample(ctx, goal, 5, generator=torch.Generator().manual_seed(3))
    assert a.shape == (5, 8, 2) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)  # seeded
    assert pol.sample(ctx, None, 2).shape == (2, 8, 2)  # exploration: goal masked
    assert isinstance(pol.predict_distance(ctx, goal), float)
    with pytest.raises(ValueError, match="context frames"):
        pol.sample(ctx[:2], goal, 1)

    # a correction that moves only one normalised delta (waypoints j.. shifted together), away from the clip
    acts = pol.model.normaliser.waypoints_to_actions(torch.from_numpy(a)).numpy()
    corr = torch.zeros(5, 8, 2)
    for k in range(5):
        j, ax = np.argwhere(np.abs(acts[k]) < 0.9)[0]
        corr[k, j:, ax] = 0.01
    calls = []

    def guidance(wp, i, n):
        assert wp.shape == (5, 8, 2) and wp.dtype == torch.float32
        wp.requires_grad_(True)  # the callback may differentiate a cost
        cost = (wp[:, -1, 1] ** 2).sum()
        (grad,) = torch.autograd.grad(cost, wp)
        assert grad.shape == wp.shape
        calls.append(i)
        return corr if i == n - 1 else None

    g = pol.sample(ctx, goal, 5, guidance=guidance, generator=torch.Generator().manual_seed(3))
    assert calls == list(range(10))
    # a correction at the last step moves the result by exactly -correction
    np.testing.assert_allclose(g, a - corr.numpy(), atol=2e-4)


@pytest.mark.parametrize("kind", ["nomad", "flownav"])
def test_fast_sampling_gives_the_eager_numbers_within_rounding_and_leaves_the_model_alone(runs, kind, monkeypatch):
    from metricnet_data.models.nomad.unet1d import SamplingUnet1D
    from metricnet_data.models.tracing import TracedPerSignature as TracedSampler

    fast, eager = load_policy(runs[kind]), load_policy(runs[kind], fast=False)
    assert fast.model.state_dict().keys() == eager.model.state_dict().keys()  # not a submodule
    ctx, goal = _frames(), _frames(1, seed=1)[0]
    for k in (1, 3, 1):
        for g in (goal, None):
            a = fast.sample(ctx, g, k, generator=torch.Generator().manual_seed(k))
            b = eager.sample(ctx, g, k, generator=torch.Generator().manual_seed(k))
            np.testing.assert_allclose(a, b, rtol=0, atol=2e-5 * max(1.0, float(np.abs(b).max())))
            assert not np.array_equal(a, eager.sample(ctx, g, k, generator=torch.Generator().manual_seed(k + 7)))
    form, plain = fast.model._sample_net
    assert isinstance(form, TracedSampler) and isinstance(form.module, SamplingUnet1D) and eager.model._sample_net is None
    traced = list(form._traced.values())
    assert len(traced) == 1 and traced[0] is not False  # one trace for K = 1 and K = 3
    assert all(next(iter(form._shapes.values())).values())  # each batch size checked against eager
    monkeypatch.setenv("METRICNET_FAST_UNET", "0")  # the plain U-Net, traced: eager's bits
    for k in (1, 3):
        a = fast.sample(ctx, goal, k, generator=torch.Generator().manual_seed(k))
        b = eager.sample(ctx, goal, k, generator=torch.Generator().manual_seed(k))
        np.testing.assert_array_equal(a, b)


def test_sampling_form_follows_the_weights(runs):
    """The sampling form is a copy of the convolution weights: changing a parameter rebuilds it."""
    pol = load_policy(runs["nomad"])
    ctx, goal = _frames(), _frames(1, seed=1)[0]
    a = pol.sample(ctx, goal, 2, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        pol.model.noise_net.final[1].weight.mul_(3.0)
    b = pol.sample(ctx, goal, 2, generator=torch.Generator().manual_seed(0))
    eager = load_policy(runs["nomad"], fast=False)
    with torch.no_grad():
        eager.model.noise_net.final[1].weight.mul_(3.0)
    c = eager.sample(ctx, goal, 2, generator=torch.Generator().manual_seed(0))
    assert not np.allclose(a, b)
    np.testing.assert_allclose(b, c, rtol=0, atol=2e-5 * max(1.0, float(np.abs(c).max())))


@pytest.mark.parametrize("predict_scale", [True, False])
def test_sampling_unet_matches_the_unet(predict_scale):
    from metricnet_data.models.nomad.unet1d import SamplingUnet1D, fast_mish

    x = torch.linspace(-30, 30, 2001)
    np.testing.assert_allclose(fast_mish(x).numpy(), torch.nn.functional.mish(x).numpy(), rtol=0, atol=2e-6)
    torch.manual_seed(0)
    net = ConditionalUnet1D(input_dim=2, cond_dim=16, down_dims=(16, 32, 64), time_embed_dim=16, groups=4,
                            cond_predict_scale=predict_scale).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))  # non-zero biases and norms everywhere
    form = SamplingUnet1D(net, 8).eval()
    ctx = torch.randn(3, 16)
    rows = torch.tensor([0, 0, 1, 2, 2, 2])
    x = torch.randn(6, 8, 2)
    with torch.no_grad():
        ref = net(x, torch.full((6,), 4.0), ctx[rows])
        out = form(x, torch.tensor([4.0]), ctx, rows)
        other = form(x, torch.tensor([5.0]), ctx, rows)
    np.testing.assert_allclose(out.numpy(), ref.numpy(), rtol=0, atol=1e-5)
    assert not torch.allclose(out, other)  # the time reaches the output
    with pytest.raises(ValueError, match="length 8"):
        form(torch.randn(2, 4, 2), torch.tensor([4.0]), ctx, rows[:2])


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::torch.jit.TracerWarning")
def test_traced_sampler_falls_back_to_eager_when_the_trace_differs(monkeypatch):
    from metricnet_data.models.tracing import TracedPerSignature as TracedSampler

    net = ConditionalUnet1D(input_dim=2, cond_dim=16, down_dims=(16, 32), time_embed_dim=16, groups=4).eval()
    real = torch.jit.trace
    monkeypatch.setattr(torch.jit, "trace", lambda m, args, **kw: (lambda *a: real(m, args, **kw)(*a) + 1e-3))
    ts = TracedSampler(net)
    x, t, c = torch.randn(2, 8, 2), torch.tensor([3, 3]), torch.randn(2, 16)
    with torch.no_grad():
        assert torch.equal(ts(x, t, c), net(x, t, c))
    assert list(ts._traced.values()) == [False]  # refused: this signature stays eager
    monkeypatch.setattr(torch.jit, "trace", lambda *a, **kw: (_ for _ in ()).throw(RuntimeError("untraceable")))
    with torch.no_grad():
        assert torch.equal(ts(x[:1], t[:1], c[:1]), net(x[:1], t[:1], c[:1]))
    y = ts(x, t, c)  # autograd on: always eager, so gradients flow
    assert y.requires_grad and len(ts._traced) == 2


def test_metricnet_handle(runs):
    sc = load_metricnet(runs["scalenet"])
    frame = _frames(1)[0]
    wp = np.cumsum(np.random.default_rng(0).uniform(0.2, 1.0, (3, 8, 2)), axis=1)
    phi = sc.predict(frame, wp)
    assert phi.shape == (3,) and phi.dtype == np.float32
    np.testing.assert_allclose(sc.predict(frame, wp * 4.0), phi, rtol=1e-5)  # renormalised internally
    metric = sc.metric_waypoints(frame, wp)
    assert metric.shape == (3, 8, 2)
    with pytest.raises(ValueError, match="expected a .*scalenet|expected nomad or flownav"):
        load_policy(runs["scalenet"])
