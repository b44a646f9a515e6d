"""tools/convert_resnet18.py and the .npz loader: key mapping, strictness, parity with torch."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hrjax.errors import HrjaxError
from hrjax.models import (
    HRModel,
    ResNet18Encoder,
    convert_torchvision_resnet18,
    load_pretrained_encoders,
    load_resnet18_npz,
    read_resnet18_npz,
)
from hrjax.models.resnet import IMAGE_MEAN, IMAGE_STD

REPO_ROOT = Path(__file__).resolve().parents[1]

# Initialisation and compilation dominate here; float32 parity does not depend on XLA's optimisations.


def _load_tool():
    path = REPO_ROOT / "tools" / "convert_resnet18.py"
    spec = importlib.util.spec_from_file_location("convert_resnet18", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _torchvision_shapes() -> dict[str, tuple[int, ...]]:
    """Key -> shape of torchvision's resnet18 state dict, written out from its architecture."""
    shapes = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix, c):
        for name in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.{name}"] = (c,)
        shapes[f"{prefix}.num_batches_tracked"] = ()

    bn("bn1", 64)
    for layer, (cin, cout) in enumerate(((64, 64), (64, 128), (128, 256), (256, 512)), start=1):
        for block in (0, 1):
            p = f"layer{layer}.{block}"
            shapes[f"{p}.conv1.weight"] = (cout, cin if block == 0 else cout, 3, 3)
            bn(f"{p}.bn1", cout)
            shapes[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
            bn(f"{p}.bn2", cout)
        if layer > 1:
            shapes[f"layer{layer}.0.downsample.0.weight"] = (cout, cin, 1, 1)
            bn(f"layer{layer}.0.downsample.1", cout)
    shapes["fc.weight"] = (1000, 512)
    shapes["fc.bias"] = (1000,)
    return shapes


def _fake_state_dict(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for key, shape in _torchvision_shapes().items():
        if key.endswith("num_batches_tracked"):
            out[key] = np.array(7, np.int64)
        elif key.endswith("running_var"):
            out[key] = rng.uniform(0.5, 2.0, shape).astype(np.float32)
        else:
            out[key] = rng.normal(size=shape).astype(np.float32)
    return out


def _hwio(torch_weight: np.ndarray) -> np.ndarray:
    """torch (O, I, kh, kw) -> flax (kh, kw, I, O), written as an index map."""
    return np.einsum("oihw->hwio", torch_weight)


@pytest.fixture(scope="module")
def fake_npz(tmp_path_factory):
    state_dict = _fake_state_dict()
    path = tmp_path_factory.mktemp("weights") / "resnet18.npz"
    np.savez(path, **convert_torchvision_resnet18(state_dict))
    return state_dict, path


def test_conversion_maps_every_key_and_layout():
    state_dict = _fake_state_dict()
    arrays = convert_torchvision_resnet18(state_dict)
    # 20 convs + 20 BatchNorms x 4 arrays; fc and num_batches_tracked are dropped.
    assert len(arrays) == 20 + 20 * 4
    assert not any("fc" in k or "num_batches" in k for k in arrays)
    w = state_dict["conv1.weight"]
    k = arrays["conv1.kernel"]
    assert k.shape == (7, 7, 3, 64)
    assert k[1, 5, 2, 17] == w[17, 2, 1, 5]
    np.testing.assert_array_equal(k, _hwio(w))
    np.testing.assert_array_equal(
        arrays["layer3.0.downsample_conv.kernel"], _hwio(state_dict["layer3.0.downsample.0.weight"])
    )
    bn_names = (("weight", "scale"), ("bias", "bias"), ("running_mean", "mean"), ("running_var", "var"))
    for torch_name, name in bn_names:
        expected = state_dict[f"layer4.1.bn2.{torch_name}"]
        np.testing.assert_array_equal(arrays[f"layer4.1.bn2.{name}"], expected)
        np.testing.assert_array_equal(
            arrays[f"layer2.0.downsample_bn.{name}"], state_dict[f"layer2.0.downsample.1.{torch_name}"]
        )
    assert all(a.dtype == np.float32 for a in arrays.values())


def test_conversion_accepts_old_state_dicts_without_optional_keys():
    state_dict = {
        k: v for k, v in _fake_state_dict().items() if "num_batches" not in k and not k.startswith("fc.")
    }
    assert len(convert_torchvision_resnet18(state_dict)) == 100


def _set(key, value):
    return lambda arrays: arrays.update({key: value})


def _drop(key):
    return lambda arrays: arrays.pop(key)


def _rename(old, new):
    return lambda arrays: arrays.update({new: arrays.pop(old)})


@pytest.mark.parametrize(
    "edit,message",
    [
        (_set("layer5.0.conv1.weight", np.zeros(1)), "unexpected key.*'layer5.0.conv1.weight'"),
        (_drop("layer3.1.bn2.running_var"), "missing key.*'layer3.1.bn2.running_var'"),
        (_drop("layer2.0.downsample.0.weight"), "missing key.*'layer2.0.downsample.0.weight'"),
        (_set("layer1.0.conv2.weight", np.zeros((64, 64, 1, 1))), "'layer1.0.conv2.weight' has shape"),
        (_set("bn1.weight", np.zeros(64, np.int32)), "'bn1.weight' has dtype"),
        (_rename("conv1.weight", "module.conv1.weight"), "unexpected key.*'module.conv1.weight'"),
    ],
)
def test_conversion_rejects_anything_but_resnet18(edit, message):
    state_dict = _fake_state_dict()
    edit(state_dict)
    with pytest.raises(HrjaxError, match=message):
        convert_torchvision_resnet18(state_dict, source="w.pth")


def test_loader_writes_every_variable(fake_npz):
    state_dict, path = fake_npz
    encoder = nnx.eval_shape(lambda: ResNet18Encoder(3, rngs=nnx.Rngs(0)))
    load_resnet18_npz(encoder, path)
    np.testing.assert_array_equal(encoder.conv1.kernel[...], _hwio(state_dict["conv1.weight"]))
    np.testing.assert_array_equal(
        encoder.layer4[0].downsample_conv.kernel[...], _hwio(state_dict["layer4.0.downsample.0.weight"])
    )
    np.testing.assert_array_equal(encoder.layer2[1].bn1.var[...], state_dict["layer2.1.bn1.running_var"])
    np.testing.assert_array_equal(encoder.bn1.scale[...], state_dict["bn1.weight"])
    assert isinstance(encoder.bn1.mean, nnx.BatchStat)


def test_loader_repeats_conv1_for_a_pair(fake_npz):
    state_dict, path = fake_npz
    encoder = nnx.eval_shape(lambda: ResNet18Encoder(6, rngs=nnx.Rngs(0)))
    load_resnet18_npz(encoder, path)
    kernel = _hwio(state_dict["conv1.weight"])
    assert encoder.conv1.kernel.shape == (7, 7, 6, 64)
    np.testing.assert_array_equal(encoder.conv1.kernel[...], np.concatenate([kernel, kernel], axis=2) / 2)
    layer1_kernel = _hwio(state_dict["layer1.0.conv1.weight"])
    np.testing.assert_array_equal(encoder.layer1[0].conv1.kernel[...], layer1_kernel)


def test_loader_fills_every_encoder_of_the_model(fake_npz):
    state_dict, path = fake_npz
    model = nnx.eval_shape(lambda: HRModel(2, rngs=nnx.Rngs(0)))
    load_pretrained_encoders(model, path)
    expected = _hwio(state_dict["layer3.1.conv2.weight"])
    for encoder in (model.depth_net.encoder, model.pose_nets[0].encoder, model.pose_nets[1].encoder):
        np.testing.assert_array_equal(encoder.layer3[1].conv2.kernel[...], expected)
    assert model.pose_nets[1].encoder.conv1.kernel.shape[2] == 6


def _rewrite(path, tmp_path, edit):
    arrays = read_resnet18_npz(path)
    edit(arrays)
    out = tmp_path / "edited.npz"
    np.savez(out, **arrays)
    return out


@pytest.mark.parametrize(
    "edit,message",
    [
        (_set("fc.kernel", np.zeros((512, 10), np.float32)), "unexpected key.*'fc.kernel'"),
        (_drop("layer4.1.bn1.mean"), "missing key.*'layer4.1.bn1.mean'"),
        (_set("layer1.1.bn2.scale", np.zeros(32, np.float32)), "'layer1.1.bn2.scale' has shape"),
        (_set("conv1.kernel", np.zeros((7, 7, 4, 64), np.float32)), "'conv1.kernel' has 4 input channels"),
    ],
)
def test_loader_rejects_mismatches_without_partial_writes(fake_npz, tmp_path, edit, message):
    _, path = fake_npz
    edited = _rewrite(path, tmp_path, edit)
    encoder = nnx.eval_shape(lambda: ResNet18Encoder(6, rngs=nnx.Rngs(0)))
    before = jax.tree_util.tree_map(lambda x: x, nnx.state(encoder))
    with pytest.raises(HrjaxError, match=message):
        load_resnet18_npz(encoder, edited)
    for x, y in zip(jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(nnx.state(encoder))):
        assert x is y


def test_loader_rejects_other_widths(fake_npz):
    _, path = fake_npz
    encoder = nnx.eval_shape(lambda: ResNet18Encoder(3, 0.5, rngs=nnx.Rngs(0)))
    with pytest.raises(HrjaxError, match="has shape .* width 1"):
        load_resnet18_npz(encoder, path)


def test_read_npz_errors(tmp_path):
    with pytest.raises(HrjaxError, match="not found"):
        read_resnet18_npz(tmp_path / "absent.npz")
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a zip file")
    with pytest.raises(HrjaxError, match="broken.npz: not a readable .npz"):
        read_resnet18_npz(broken)


def test_tool_without_torch_says_torch_is_needed(tmp_path, monkeypatch, capsys):
    tool = _load_tool()
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch now raises ImportError
    assert tool.main([str(tmp_path / "w.pth"), str(tmp_path / "w.npz")]) == 2
    err = capsys.readouterr().err
    assert "needs PyTorch" in err and err.count("\n") == 1
    assert not (tmp_path / "w.npz").exists()


# --- parity with a torch ResNet18 that has torchvision's state-dict keys -----------------------


def _torch_resnet18(in_channels: int = 3):
    import torch
    from torch import nn

    class BasicBlock(nn.Module):
        def __init__(self, cin, cout, stride):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(cout)
            self.relu = nn.ReLU(inplace=True)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(cout)
            self.downsample = None
            if stride != 1 or cin != cout:
                self.downsample = nn.Sequential(
                    nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
                )

        def forward(self, x):
            identity = x if self.downsample is None else self.downsample(x)
            out = self.relu(self.bn1(self.conv1(x)))
            return self.relu(self.bn2(self.conv2(out)) + identity)

    class ResNet18(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
            self.bn1 = nn.BatchNorm2d(64)
            self.relu = nn.ReLU(inplace=True)
            self.maxpool = nn.MaxPool2d(3, 2, 1)
            layers = ((64, 64, 1), (64, 128, 2), (128, 256, 2), (256, 512, 2))
            for i, (cin, cout, stride) in enumerate(layers, start=1):
                blocks = nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1))
                setattr(self, f"layer{i}", blocks)
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(512, 1000)

        def features(self, x):  # Monodepth2's ResnetEncoder.forward on an already normalised input
            f = [self.relu(self.bn1(self.conv1(x)))]
            f.append(self.layer1(self.maxpool(f[-1])))
            for name in ("layer2", "layer3", "layer4"):
                f.append(getattr(self, name)(f[-1]))
            return f

    torch.manual_seed(0)
    model = ResNet18()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.2)
                m.running_mean.normal_(0.0, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    return model


@pytest.fixture(scope="module")
def torch_reference(tmp_path_factory):
    torch = pytest.importorskip("torch")
    model = _torch_resnet18()
    folder = tmp_path_factory.mktemp("torch")
    pth, npz = folder / "resnet18.pth", folder / "resnet18.npz"
    torch.save(model.state_dict(), pth)
    assert _load_tool().main([str(pth), str(npz)]) == 0
    return torch, model, pth, npz


# One jitted function for every test: encoders with equal structure share its compilations.
_jitted_forward = nnx.jit(lambda encoder, images: encoder(images))


def _forward(encoder, images):
    # Full float32 convolutions also on accelerators whose default is TF32 or bfloat16 passes.
    with jax.default_matmul_precision("highest"):
        return _jitted_forward(encoder, images)


def _pretrained_encoder(in_channels, npz):
    """An encoder whose every variable comes from ``npz`` (no random initialisation needed)."""
    encoder = nnx.eval_shape(lambda: ResNet18Encoder(in_channels, rngs=nnx.Rngs(0)))
    load_resnet18_npz(encoder, npz)
    return encoder


def _compare_features(jax_features, torch_features):
    assert len(jax_features) == len(torch_features) == 5
    for level, (j, t) in enumerate(zip(jax_features, torch_features)):
        t = t.detach().numpy().transpose(0, 2, 3, 1)
        assert j.shape == t.shape, level
        scale = float(np.max(np.abs(t)))
        # Measured on CPU: at most 7e-6 of the feature's largest magnitude (train mode, layer4).
        np.testing.assert_allclose(np.asarray(j), t, rtol=1e-5, atol=2e-5 * scale, err_msg=f"feature {level}")


def _images(seed, channels=3):
    return np.asarray(jax.random.uniform(jax.random.key(seed), (2, 64, 96, channels), jnp.float32))


def _torch_input(torch, images):
    return torch.from_numpy(((images - IMAGE_MEAN) / IMAGE_STD).transpose(0, 3, 1, 2).copy())


@pytest.mark.integration
def test_parity_with_torch_eval_and_train(torch_reference):
    torch, model, pth, npz = torch_reference
    encoder = _pretrained_encoder(3, npz)
    images = _images(0)

    model.eval()
    encoder.eval()
    with torch.no_grad():
        _compare_features(_forward(encoder, images), model.features(_torch_input(torch, images)))

    # Train mode: batch statistics in the forward pass, running statistics updated with momentum 0.1.
    old_mean = model.bn1.running_mean.clone().numpy()
    old_var = model.bn1.running_var.clone().numpy()
    model.train()
    encoder.train()
    with torch.no_grad():
        _compare_features(_forward(encoder, images), model.features(_torch_input(torch, images)))
    np.testing.assert_allclose(encoder.bn1.mean[...], model.bn1.running_mean.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        encoder.layer4[1].bn2.mean[...], model.layer4[1].bn2.running_mean.numpy(), rtol=1e-4, atol=1e-5
    )
    # torch feeds the unbiased batch variance into running_var, flax the biased one (n = B*h*w).
    n = 2 * 32 * 48
    torch_batch_var = (model.bn1.running_var.numpy() - 0.9 * old_var) / 0.1
    np.testing.assert_allclose(
        encoder.bn1.var[...], 0.9 * old_var + 0.1 * torch_batch_var * (n - 1) / n, rtol=1e-4, atol=1e-5
    )
    assert not np.allclose(encoder.bn1.mean[...], old_mean)


@pytest.mark.integration
def test_parity_with_torch_for_the_pair_encoder(torch_reference):
    torch, _, pth, npz = torch_reference
    encoder = _pretrained_encoder(6, npz)
    encoder.eval()
    state = torch.load(pth, weights_only=True)  # as converted (the train test moved the model's stats)
    single_model = _torch_resnet18(3)
    single_model.load_state_dict(state)
    single_model.eval()
    # Monodepth2's multi-image encoder: conv1 weights concatenated over the inputs and halved.
    pair_model = _torch_resnet18(6)
    state["conv1.weight"] = torch.cat([state["conv1.weight"]] * 2, 1) / 2
    pair_model.load_state_dict(state)
    pair_model.eval()
    pair = np.concatenate([_images(1), _images(2)], axis=-1)
    with torch.no_grad():
        _compare_features(_forward(encoder, pair), pair_model.features(_torch_input(torch, pair)))
        # The pair (x, x) sees what the single-image ImageNet network sees on x.
        x = _images(3)
        _compare_features(
            _forward(encoder, np.concatenate([x, x], axis=-1)), single_model.features(_torch_input(torch, x))
        )


def test_tool_rejects_files_that_are_not_plain_state_dicts(torch_reference, tmp_path, capsys):
    torch, model, _, _ = torch_reference
    tool = _load_tool()
    checkpoint = tmp_path / "checkpoint.pth"
    torch.save({"state_dict": model.state_dict(), "epoch": 3}, checkpoint)
    assert tool.main([str(checkpoint), str(tmp_path / "a.npz")]) == 2
    assert "key 'state_dict' holds a" in capsys.readouterr().err
    pickled = tmp_path / "object.pth"
    torch.save(argparse.Namespace(weights=1), pickled)  # arbitrary pickles are refused (weights_only)
    assert tool.main([str(pickled), str(tmp_path / "b.npz")]) == 2
    assert "cannot read as a PyTorch state dict" in capsys.readouterr().err
    assert not (tmp_path / "a.npz").exists() and not (tmp_path / "b.npz").exists()
