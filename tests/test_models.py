"""DepthNet, PoseNet and HRModel: shapes, ranges, BatchNorm modes, parameter counts, gradients."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hrjax.errors import HrjaxError
from hrjax.models import DepthDecoder, DepthNet, HRModel, PoseDecoder, PoseNet, ResNet18Encoder, count_params

# Initialisation and compilation dominate here; the checks do not depend on XLA's optimisations.

TINY = 1 / 16
H, W = 64, 96


def _images(seed: int, batch: int = 2, height: int = H, width: int = W) -> jax.Array:
    return jax.random.uniform(jax.random.key(seed), (batch, height, width, 3), jnp.float32)


# Shared jitted calls: networks of equal structure, mode and input shape reuse one compilation.
_apply = nnx.jit(lambda net, x: net(x))
_apply_pair = nnx.jit(lambda net, a, b: net(a, b))


def _params_equal(a: nnx.Module, b: nnx.Module) -> bool:
    leaves_a = jax.tree_util.tree_leaves(nnx.state(a, nnx.Param))
    leaves_b = jax.tree_util.tree_leaves(nnx.state(b, nnx.Param))
    return len(leaves_a) == len(leaves_b) and all(np.array_equal(x, y) for x, y in zip(leaves_a, leaves_b))


@pytest.fixture(scope="module")
def tiny_depth_net() -> DepthNet:
    return DepthNet(TINY, rngs=nnx.Rngs(0))


@pytest.fixture(scope="module")
def tiny_pose_net() -> PoseNet:
    return PoseNet(TINY, rngs=nnx.Rngs(1))


def test_depth_net_shapes_and_range(tiny_depth_net):
    net = nnx.clone(tiny_depth_net)
    for mode in ("train", "eval"):
        getattr(net, mode)()
        disps = _apply(net, _images(0))
        assert [d.shape for d in disps] == [(2, H // 2**s, W // 2**s) for s in range(4)]
        for d in disps:
            assert d.dtype == jnp.float32
            assert bool(jnp.all(jnp.isfinite(d)))
            assert float(d.min()) > 0.01 and float(d.max()) < 10.01


def test_pose_net_shape_order_and_scale(tiny_pose_net):
    net = nnx.clone(tiny_pose_net)
    net.eval()
    target, reference = _images(1), _images(2)
    forward = _apply_pair
    pose = forward(net, target, reference)
    assert pose.shape == (2, 6) and pose.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(pose)))
    # The 0.01 output scale keeps a fresh network's prediction near the identity.
    assert float(jnp.max(jnp.abs(pose))) < 0.05
    # The pair is ordered: swapping target and reference is a different input.
    swapped = forward(net, reference, target)
    assert not np.allclose(pose, swapped, rtol=0, atol=1e-7)


def test_pose_net_rejects_mismatched_pair(tiny_pose_net):
    with pytest.raises(HrjaxError, match="same shape"):
        tiny_pose_net(_images(0), _images(1, batch=1))


@pytest.mark.parametrize("height,width", [(48, 64), (64, 80), (16, 32)])
def test_size_not_divisible_by_32_is_an_error(tiny_depth_net, tiny_pose_net, height, width):
    images = _images(0, 1, height, width)
    with pytest.raises(HrjaxError, match=f"{height}x{width}.*multiple of 32"):
        tiny_depth_net(images)
    with pytest.raises(HrjaxError, match=f"{height}x{width}.*multiple of 32"):
        tiny_pose_net(images, images)


def test_wrong_channel_count_is_an_error(tiny_depth_net):
    with pytest.raises(HrjaxError, match=r"\(B, H, W, 3\)"):
        tiny_depth_net(jnp.zeros((1, 64, 64, 4)))
    with pytest.raises(HrjaxError, match=r"\(B, H, W, 3\)"):
        tiny_depth_net(jnp.zeros((64, 64, 3)))


def test_construction_is_deterministic_in_the_key():
    a = DepthNet(TINY, rngs=nnx.Rngs(7))
    b = DepthNet(TINY, rngs=nnx.Rngs(7))
    c = DepthNet(TINY, rngs=nnx.Rngs(8))
    assert _params_equal(a, b)
    assert not _params_equal(a, c)
    a.eval()
    b.eval()
    forward = _apply
    images = _images(3)
    out_a, out_a_again, out_b = forward(a, images), forward(a, images), forward(b, images)
    for x, y, z in zip(out_a, out_a_again, out_b):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)


def test_batchnorm_train_updates_statistics_with_torch_momentum(tiny_depth_net):
    net = nnx.clone(tiny_depth_net)
    net.train()
    images = _images(4)
    _apply(net, images)
    # Independent reference for bn1's batch statistics: conv1 on the normalised input with lax.
    x = (images - 0.45) / 0.225
    conv1 = jax.lax.conv_general_dilated(
        x, net.encoder.conv1.kernel[...], (2, 2), ((3, 3), (3, 3)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    assert conv1.shape == (2, H // 2, W // 2, net.encoder.num_channels[0])
    batch_mean = np.mean(np.asarray(conv1, np.float64), axis=(0, 1, 2))
    batch_var = np.var(np.asarray(conv1, np.float64), axis=(0, 1, 2))
    # torch momentum 0.1: running = 0.9 running + 0.1 batch, from mean 0 and var 1.
    np.testing.assert_allclose(net.encoder.bn1.mean[...], 0.1 * batch_mean, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(net.encoder.bn1.var[...], 0.9 + 0.1 * batch_var, rtol=1e-4, atol=1e-6)


def test_batchnorm_eval_uses_running_statistics(tiny_depth_net):
    net = nnx.clone(tiny_depth_net)
    forward = _apply
    images = _images(5)
    net.train()
    forward(net, images)  # non-trivial running statistics
    net.eval()
    stats_before = jax.tree_util.tree_map(np.asarray, nnx.state(net, nnx.BatchStat))
    together = forward(net, images)
    alone = forward(net, images[:1])
    stats_after = nnx.state(net, nnx.BatchStat)
    for x, y in zip(jax.tree_util.tree_leaves(stats_before), jax.tree_util.tree_leaves(stats_after)):
        np.testing.assert_array_equal(x, y)
    # Eval: an example's output does not depend on the rest of the batch.
    for t, a in zip(together, alone):
        np.testing.assert_allclose(t[:1], a, rtol=1e-5, atol=1e-6)
    # Train: it does (batch statistics), and it differs from eval.
    net.train()
    together_train = forward(net, images)
    alone_train = forward(net, images[:1])
    assert not np.allclose(together_train[0][:1], alone_train[0], rtol=0, atol=1e-4)
    assert not np.allclose(together_train[0], together[0], rtol=0, atol=1e-4)


def test_hr_model_has_separate_pose_nets_and_loss_weights():
    model = HRModel(3, TINY, w_t_init=0.5, w_q_init=-2.5, rngs=nnx.Rngs(0))
    assert isinstance(model.depth_net, DepthNet)
    assert len(model.pose_nets) == 3 and all(isinstance(p, PoseNet) for p in model.pose_nets)
    for i in range(3):
        for j in range(i + 1, 3):
            assert not _params_equal(model.pose_nets[i], model.pose_nets[j])
    model.eval()
    target, reference = _images(6), _images(7)
    poses = [_apply_pair(p, target, reference) for p in model.pose_nets]
    assert not np.allclose(poses[0], poses[1], rtol=0, atol=1e-7)
    for name, value in (("w_t", 0.5), ("w_q", -2.5)):
        param = getattr(model, name)
        assert isinstance(param, nnx.Param)
        assert param.shape == () and param.dtype == jnp.float32
        assert float(param[...]) == value
    # The scalars are trainable parameters of the model; each pose net adds the same count.
    per_pose_net = count_params(model.pose_nets[0])
    assert count_params(model) == count_params(model.depth_net) + 3 * per_pose_net + 2


def test_hr_model_defaults_and_invalid_count():
    model = nnx.eval_shape(lambda: HRModel(1, TINY, rngs=nnx.Rngs(0)))
    assert len(model.pose_nets) == 1
    with pytest.raises(HrjaxError, match="num_pose_nets"):
        HRModel(0, TINY, rngs=nnx.Rngs(0))
    with pytest.raises(HrjaxError, match="num_pose_nets"):
        HRModel(2.0, TINY, rngs=nnx.Rngs(0))


@pytest.mark.integration
def test_grad_through_split_and_merge():
    model = HRModel(2, TINY, rngs=nnx.Rngs(0))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    target, reference = _images(8), _images(9)

    def loss_fn(params, rest):
        m = nnx.merge(graphdef, params, rest, copy=True)
        disps = m.depth_net(target)
        loss = sum(jnp.mean(1.0 / d) for d in disps)
        for pose_net in m.pose_nets:
            loss = loss + 100.0 * jnp.sum(pose_net(target, reference) ** 2)
        loss = loss + m.w_t[...] + 2.0 * m.w_q[...]
        return loss, nnx.state(m, nnx.BatchStat)

    grads, new_stats = jax.jit(jax.grad(loss_fn, has_aux=True))(params, rest)
    leaves = jax.tree_util.tree_leaves(grads)
    assert leaves and all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert float(grads["w_t"][...]) == pytest.approx(1.0)
    assert float(grads["w_q"][...]) == pytest.approx(2.0)
    for sub in (grads["depth_net"], grads["pose_nets"][0], grads["pose_nets"][1]):
        assert sum(float(jnp.sum(jnp.abs(g))) for g in jax.tree_util.tree_leaves(sub)) > 0
    # New batch statistics come back as aux; the model itself is untouched (copy=True).
    new_mean = new_stats["depth_net"]["encoder"]["bn1"]["mean"][...]
    assert float(jnp.max(jnp.abs(new_mean))) > 0
    np.testing.assert_array_equal(model.depth_net.encoder.bn1.mean[...], 0.0)
    nnx.update(model, new_stats)
    np.testing.assert_array_equal(model.depth_net.encoder.bn1.mean[...], new_mean)


def test_bn_axis_name_synchronises_statistics_across_shards():
    sharded = DepthNet(TINY, bn_axis_name="data", rngs=nnx.Rngs(0))
    whole = DepthNet(TINY, rngs=nnx.Rngs(0))
    bns = [m for _, m in nnx.iter_graph(sharded) if isinstance(m, nnx.BatchNorm)]
    assert len(bns) == 20 and all(bn.axis_name == "data" for bn in bns)
    images = _images(11, batch=4)
    graphdef, state = nnx.split(sharded)

    def per_shard(x):
        m = nnx.merge(graphdef, state, copy=True)
        return m(x)[0], nnx.state(m, nnx.BatchStat)

    # Two shards of 2 under a named axis reproduce the statistics of the whole batch of 4.
    disp_shards, stats_shards = jax.jit(jax.vmap(per_shard, axis_name="data"))(images.reshape(2, 2, H, W, 3))
    disp_whole = _apply(whole, images)[0]
    np.testing.assert_allclose(disp_shards.reshape(4, H, W), disp_whole, rtol=1e-5, atol=1e-5)
    mean_whole = whole.encoder.layer3[0].bn2.mean[...]
    mean_shard_1 = stats_shards["encoder"]["layer3"][0]["bn2"]["mean"][...][1]
    np.testing.assert_allclose(mean_shard_1, mean_whole, rtol=1e-4, atol=1e-6)


# --- parity of the decoders with Monodepth2's layers written in torch ---------------------------


def _to_torch_conv(torch_conv, flax_conv):
    import torch

    with torch.no_grad():
        torch_conv.weight.copy_(torch.tensor(np.asarray(flax_conv.kernel[...]).transpose(3, 2, 0, 1)))
        torch_conv.bias.copy_(torch.tensor(np.asarray(flax_conv.bias[...])))


def test_decoders_match_monodepth2_in_torch(tiny_depth_net, tiny_pose_net):
    torch = pytest.importorskip("torch")
    nn, F = torch.nn, torch.nn.functional
    depth_decoder, pose_decoder = tiny_depth_net.decoder, tiny_pose_net.decoder
    assert isinstance(depth_decoder, DepthDecoder) and isinstance(pose_decoder, PoseDecoder)
    encoder_channels = (4, 4, 8, 16, 32)  # 1/16 of ResNet18's
    dec = [1, 2, 4, 8, 16]  # 1/16 of Monodepth2's

    def conv3x3(i, o):  # Monodepth2's Conv3x3 + ConvBlock: reflection pad, 3x3 conv, ELU
        return nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d(i, o, 3))

    up0 = [conv3x3(encoder_channels[4] if i == 4 else dec[i + 1], dec[i]) for i in range(5)]
    up1 = [conv3x3(dec[i] + (encoder_channels[i - 1] if i > 0 else 0), dec[i]) for i in range(5)]
    disp = [conv3x3(dec[s], 1) for s in range(4)]
    for i in range(5):
        _to_torch_conv(up0[i][1], depth_decoder.upconv_0[i].conv.conv)
        _to_torch_conv(up1[i][1], depth_decoder.upconv_1[i].conv.conv)
    for s in range(4):
        _to_torch_conv(disp[s][1], depth_decoder.dispconv[s].conv)

    rng = np.random.default_rng(0)
    sizes = [(32, 48), (16, 24), (8, 12), (4, 6), (2, 3)]
    features = [
        np.maximum(rng.normal(size=(2, h, w, c)), 0).astype(np.float32)
        for (h, w), c in zip(sizes, encoder_channels)
    ]
    with torch.no_grad():
        tf = [torch.from_numpy(f.transpose(0, 3, 1, 2)) for f in features]
        x = tf[-1]
        expected = {}
        for i in range(4, -1, -1):
            x = F.elu(up0[i](x))
            x = [F.interpolate(x, scale_factor=2, mode="nearest")]
            if i > 0:
                x += [tf[i - 1]]
            x = F.elu(up1[i](torch.cat(x, 1)))
            if i < 4:
                expected[i] = torch.sigmoid(disp[i](x))[:, 0].numpy()
    with jax.default_matmul_precision("highest"):  # full float32 also where TF32 is the default
        got = _apply(depth_decoder, [jnp.asarray(f) for f in features])
        got_pose = _apply(pose_decoder, jnp.asarray(features[-1]))
    for s in range(4):
        assert got[s].shape == (2, 64 // 2**s, 96 // 2**s)
        np.testing.assert_allclose(got[s], expected[s], rtol=1e-5, atol=1e-6)

    c = dec[-1]
    squeeze, pose2 = nn.Conv2d(32, c, 1), nn.Conv2d(c, 6, 1)
    pose0, pose1 = nn.Conv2d(c, c, 3, 1, 1), nn.Conv2d(c, c, 3, 1, 1)
    _to_torch_conv(squeeze, pose_decoder.squeeze)
    _to_torch_conv(pose0, pose_decoder.pose_0)
    _to_torch_conv(pose1, pose_decoder.pose_1)
    _to_torch_conv(pose2, pose_decoder.pose_2)
    with torch.no_grad():
        out = F.relu(squeeze(tf[-1]))
        out = F.relu(pose1(F.relu(pose0(out))))
        expected_pose = (0.01 * pose2(out).mean(3).mean(2)).numpy()
    assert got_pose.shape == (2, 6)
    np.testing.assert_allclose(got_pose, expected_pose, rtol=1e-5, atol=1e-8)


# --- full size ---------------------------------------------------------------------------------


def _conv_params(k: int, i: int, o: int, bias: bool) -> int:
    return k * k * i * o + (o if bias else 0)


def _resnet18_params(in_channels: int) -> int:
    """Trainable parameters of torchvision's resnet18 without fc, by formula."""
    total = _conv_params(7, in_channels, 64, False) + 2 * 64
    for i, o in ((64, 64), (64, 128), (128, 256), (256, 512)):
        total += _conv_params(3, i, o, False) + _conv_params(3, o, o, False) + 4 * o
        total += _conv_params(3, o, o, False) + _conv_params(3, o, o, False) + 4 * o
        if i != o:
            total += _conv_params(1, i, o, False) + 2 * o
    return total


def _depth_decoder_params() -> int:
    enc, dec = (64, 64, 128, 256, 512), (16, 32, 64, 128, 256)
    total = 0
    for i in range(5):
        total += _conv_params(3, enc[4] if i == 4 else dec[i + 1], dec[i], True)
        total += _conv_params(3, dec[i] + (enc[i - 1] if i > 0 else 0), dec[i], True)
    return total + sum(_conv_params(3, dec[s], 1, True) for s in range(4))


def _pose_decoder_params() -> int:
    return (
        _conv_params(1, 512, 256, True) + 2 * _conv_params(3, 256, 256, True) + _conv_params(1, 256, 6, True)
    )


def test_encoder_param_count_is_torchvision_resnet18():
    encoder = nnx.eval_shape(lambda: ResNet18Encoder(3, rngs=nnx.Rngs(0)))
    # torchvision resnet18: 11,689,512 parameters, of which fc holds 512 * 1000 + 1000.
    assert _resnet18_params(3) == 11_689_512 - (512 * 1000 + 1000) == 11_176_512
    assert count_params(encoder) == 11_176_512
    # Running mean and var of every BatchNorm: half the BN parameter count.
    bn_channels = 64 + 4 * 64 + 5 * 128 + 5 * 256 + 5 * 512
    assert count_params(encoder, nnx.BatchStat) == 2 * bn_channels


@pytest.mark.integration
def test_full_size_networks_compile_with_expected_param_counts():
    model = HRModel(1, rngs=nnx.Rngs(0))
    depth_net, pose_net = model.depth_net, model.pose_nets[0]
    assert count_params(depth_net.encoder) == 11_176_512
    assert count_params(depth_net.decoder) == _depth_decoder_params() == 3_152_724
    assert count_params(depth_net) == 11_176_512 + 3_152_724
    assert count_params(pose_net.encoder) == _resnet18_params(6) == 11_176_512 + 7 * 7 * 3 * 64
    assert count_params(pose_net.decoder) == _pose_decoder_params() == 1_313_030
    assert count_params(model) == count_params(depth_net) + count_params(pose_net) + 2

    # Initialisation as in torch: kaiming normal (fan_out) in the encoder, U(+-1/sqrt(fan_in)) in decoders.
    kernel = np.asarray(depth_net.encoder.layer4[1].conv2.kernel[...], np.float64)
    assert np.std(kernel) == pytest.approx(math.sqrt(2 / (9 * 512)), rel=0.01)
    decoder_kernel = np.asarray(pose_net.decoder.pose_0.kernel[...], np.float64)
    bound = 1 / math.sqrt(9 * 256)
    assert np.max(np.abs(decoder_kernel)) <= bound
    assert np.std(decoder_kernel) == pytest.approx(bound / math.sqrt(3), rel=0.01)

    model.eval()
    images = _images(10, 1, 64, 64)
    disps, pose = nnx.jit(lambda m, x: (m.depth_net(x), m.pose_nets[0](x, x[:, ::-1])))(model, images)
    assert [d.shape for d in disps] == [(1, 64, 64), (1, 32, 32), (1, 16, 16), (1, 8, 8)]
    assert all(bool(jnp.all((d > 0.01) & (d < 10.01))) for d in disps)
    assert pose.shape == (1, 6) and bool(jnp.all(jnp.isfinite(pose)))
