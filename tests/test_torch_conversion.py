"""Flax <-> PyTorch EAR-Net (ResNet18 encoder): converted weights give the same outputs;
torchvision import. The Lite0 encoder: test_efficientnet.py."""

import subprocess
import sys
import urllib.error

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import flagsaver

torch = pytest.importorskip("torch")

from earnet_jax import geometry, run_dir  # noqa: E402
from earnet_jax.averaging import dense as averaging  # noqa: E402
from earnet_jax.cpu import winograd  # noqa: E402
from earnet_jax.models import earnet as model_lib  # noqa: E402
from earnet_jax.torch import convert  # noqa: E402
from earnet_jax.torch import modules as torch_model  # noqa: E402

N, SIZE, WIDTHS = 3, 32, (8, 16, 32)


def tiny_config():
    cfg = model_lib.default_model_config()
    cfg.widths = WIDTHS
    cfg.pfa_width = 32
    cfg.rotation_hidden = 32
    cfg.confidence_hidden = (32, 16)
    cfg.confidence_init = "scaled"
    cfg.confidence_scale = 4.0  # confidences visibly away from 0.5, so the comparison bites
    return cfg


def _randomised(variables, seed):
    """Perturbed params (BN scale / bias and zero biases included); BatchNorm
    statistics random: mean ~ N(0, 0.3^2), var in [0.5, 2]."""
    rng = np.random.default_rng(seed)

    def perturb(path, x):
        x = np.asarray(x)
        if path[-1].key == "var":
            return rng.uniform(0.5, 2.0, x.shape).astype(np.float32)
        if path[-1].key == "mean":
            return rng.normal(0.0, 0.3, x.shape).astype(np.float32)
        # Params keep their init scale, so logits stay O(1) and 1e-4 is a tight bound.
        return (x * rng.uniform(0.8, 1.2, x.shape) + rng.normal(0.0, 0.02, x.shape)).astype(
            np.float32)

    return jax.tree_util.tree_map_with_path(perturb, variables)


@pytest.fixture(scope="module")
def converted():
    """(model_config, JAX variables with non-trivial BN statistics, TorchEARNet in eval mode)."""
    return _converted(tiny_config())


def _converted(cfg):
    net = model_lib.build_model(cfg)
    variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"), N, (SIZE, SIZE))
    variables = _randomised(variables, 0)
    module = torch_model.build_torch_model(cfg, torch_model.feature_positions(variables))
    module.load_state_dict(torch_model.jax_to_torch_state_dict(variables), strict=True)
    return cfg, variables, module.eval()


def _images(seed, shape):
    """RGB float32 in [0, 255] (both models normalise inside)."""
    return np.random.default_rng(seed).uniform(0, 255, shape).astype(np.float32)


def _assert_torch_matches_jax(cfg, variables, module, seed):
    """Both models on the same image sets: logits, relative rotations and confidences
    agree. Returns the JAX ModelOutput and the torch (rel, conf)."""
    images = _images(seed, (2, N, SIZE, SIZE, 3))
    net = model_lib.build_model(cfg)
    out = jax.jit(lambda v, x: net.apply(v, x, train=False))(variables, images)
    with torch.no_grad():
        logits, rel, conf = module(torch.from_numpy(images).permute(0, 1, 4, 2, 3))
    np.testing.assert_allclose(logits.numpy(), out.euler_logits, atol=1e-4)
    np.testing.assert_allclose(rel.numpy(), out.relative_rotations, atol=1e-4)
    np.testing.assert_allclose(conf.numpy(), out.confidences, atol=1e-4)
    return out, rel.numpy(), conf.numpy()


def test_torch_module_reproduces_jax_outputs(converted):
    cfg, variables, module = converted
    out, rel, conf = _assert_torch_matches_jax(cfg, variables, module, 1)
    assert np.ptp(conf) > 1e-3
    # Absolute rotations: the torch module's rel / conf through the JAX CARA.
    torch_rot = averaging.cara(jnp.asarray(rel), jnp.asarray(conf),
                               num_iterations=cfg.num_iterations).rotations
    np.testing.assert_allclose(torch_rot, out.rotations, atol=1e-4)


@pytest.mark.parametrize("key, value, seed", [("symmetric_pairs", True, 3)])
def test_torch_model_options_match_jax(converted, key, value, seed):
    """A model option set on both sides (the torch module's attribute of the same name)."""
    cfg, variables, module = converted
    cfg = cfg.copy_and_resolve_references()
    cfg[key] = value
    default = getattr(module, key)
    setattr(module, key, value)
    try:
        _assert_torch_matches_jax(cfg, variables, module, seed)
    finally:
        setattr(module, key, default)


def test_torch_displacement_layout_matches_jax():
    """A model built with the PFA's other input (`correlation_layout="displacements"`: its
    own PFA shape), converted and run on both sides."""
    cfg = tiny_config()
    cfg.correlation_layout = "displacements"
    cfg, variables, module = _converted(cfg)
    h = -(-SIZE // 16)
    assert torch_model.feature_positions(variables) == (2 * h - 1) ** 2
    _assert_torch_matches_jax(cfg, variables, module, 5)


def test_torch_stride_8_and_bounded_displacements_match_jax():
    """`feature_stride=8` (the encoder stops at layer2: 4 x 4 features of 32 x 32 images)
    with `max_displacement=(1, 2)` (3 x 5 offsets), converted and run on both sides."""
    cfg = tiny_config()
    cfg.update(feature_stride=8, correlation_layout="displacements", max_displacement=(1, 2))
    cfg, variables, module = _converted(cfg)
    assert "layer3_0" not in variables["params"]["encoder"]
    assert torch_model.feature_positions(variables) == 3 * 5
    _assert_torch_matches_jax(cfg, variables, module, 6)
    # A whole ResNet's state_dict (layer3 included) imports into the shorter encoder.
    _, full_variables, full_module = _converted(tiny_config())
    resnet = {k: v for k, v in full_module.state_dict().items()
              if k.split(".")[0] in ("conv1", "bn1", "layer1", "layer2", "layer3")}
    imported = torch_model.torchvision_resnet18_to_encoder(resnet, variables)
    for c in ("params", "batch_stats"):
        jax.tree_util.tree_map(np.testing.assert_array_equal, imported[c]["encoder"],
                               {k: full_variables[c]["encoder"][k]
                                for k in variables[c]["encoder"]})


def test_torch_module_refuses_match_base():
    cfg = tiny_config()
    cfg.match_base = True
    with pytest.raises(NotImplementedError, match="match_base"):
        torch_model.build_torch_model(cfg, 16)


@pytest.mark.parametrize("window", [0, 3])
def test_torch_decoding_matches_jax(window):
    """Bin logits -> angles: the torch module's decoding against `geometry.expected_angle`,
    with peaks near +-pi so that the window wraps."""
    logits = np.random.default_rng(2).normal(size=(40, 3, 60)).astype(np.float32)
    logits[:20, :, 58] += 4.0
    module = torch_model.TorchEARNet(4, num_bins=60, widths=WIDTHS, pfa_width=8,
                                     rotation_hidden=8, confidence_hidden=(8,),
                                     decoding_window=window)
    with torch.no_grad():
        angles = module._decode(torch.from_numpy(logits)).numpy()
    np.testing.assert_allclose(angles, geometry.expected_angle(jnp.asarray(logits), window),
                               atol=1e-5)


def test_torch_module_reproduces_jax_outputs_at_paper_widths(monkeypatch):
    """The paper's widths at 256x256: layer3 and the PFA run on Winograd's matmuls
    (on CPU), and the outputs still match PyTorch's convolutions."""
    cfg = model_lib.default_model_config()
    cfg.confidence_init, cfg.confidence_scale = "scaled", 4.0
    net = model_lib.build_model(cfg)
    variables = _randomised(
        model_lib.init_variables(net, jax.random.key(1, impl="rbg"), 2, (256, 256)), 1)
    module = torch_model.build_torch_model(cfg, torch_model.feature_positions(variables))
    module.load_state_dict(torch_model.jax_to_torch_state_dict(variables), strict=True)
    winograd_inputs = []
    conv3x3 = winograd.conv3x3
    monkeypatch.setattr(winograd, "conv3x3",
                        lambda x, w, p: winograd_inputs.append(x.shape) or conv3x3(x, w, p))
    images = _images(2, (1, 2, 256, 256, 3))
    out = jax.jit(lambda v, x: net.apply(v, x, train=False, use_averaging=False))(
        variables, images)
    assert ((1, 16, 16, 256) in winograd_inputs) == (jax.default_backend() == "cpu")
    with torch.no_grad():
        logits, rel, conf = module.eval()(torch.from_numpy(images).permute(0, 1, 4, 2, 3))
    # Perturbed full-width weights drive the logits to O(1e3) (XLA's
    # convolutions: 5e-7 of their largest value from PyTorch's; Winograd's: 9e-7).
    logits = logits.numpy()
    np.testing.assert_allclose(logits, out.euler_logits, atol=1e-5 * np.abs(logits).max())
    np.testing.assert_allclose(rel.numpy(), out.relative_rotations, atol=1e-4)
    np.testing.assert_allclose(conf.numpy(), out.confidences, atol=1e-4)


def test_state_dict_names_follow_torchvision(converted):
    _, variables, module = converted
    state = torch_model.jax_to_torch_state_dict(variables)
    for key in ("conv1.weight", "bn1.running_var", "bn1.num_batches_tracked",
                "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
                "layer3.1.bn2.bias", "pfa.downsample.1.running_mean", "confidence_fc3.weight"):
        assert key in state
    assert set(state) == set(module.state_dict())


def _torchvision_layout(module):
    """Encoder entries of `module.state_dict()` plus layer4 / fc, as in a full resnet18."""
    state = {k: v.clone() for k, v in module.state_dict().items()
             if k.split(".")[0] in ("conv1", "bn1", "layer1", "layer2", "layer3")}
    state["layer4.0.conv1.weight"] = torch.zeros(64, WIDTHS[-1], 3, 3)
    state["fc.weight"] = torch.zeros(1000, 64)
    state["fc.bias"] = torch.zeros(1000)
    return state


def test_torchvision_state_dict_gives_same_encoder_features(converted):
    _, _, module = converted
    encoder = torch_model.torchvision_resnet18_to_encoder(_torchvision_layout(module),
                                                          widths=WIDTHS)
    images = _images(2, (4, SIZE * 2, SIZE * 2, 3))  # encoder params fit any image size
    feats = jax.jit(model_lib.ResNetEncoder(WIDTHS).apply, static_argnums=2)(
        encoder, images, False)
    with torch.no_grad():
        expected = module.encode(torch.from_numpy(images).permute(0, 3, 1, 2))
    np.testing.assert_allclose(feats, expected.permute(0, 2, 3, 1).numpy(), atol=1e-4)


def test_torchvision_import_into_full_variables(converted):
    _, variables, module = converted
    state = _torchvision_layout(module)
    state["conv1.weight"] = state["conv1.weight"] + 1.0
    out = torch_model.torchvision_resnet18_to_encoder(state, variables)
    np.testing.assert_allclose(out["params"]["encoder"]["conv1"]["kernel"],
                               state["conv1.weight"].numpy().transpose(2, 3, 1, 0))
    assert out["params"]["pair_head"] is variables["params"]["pair_head"]


def test_torchvision_import_errors_name_the_key(converted):
    _, variables, module = converted
    state = _torchvision_layout(module)
    bad = dict(state, **{"layer3.0.conv1.weight": torch.zeros(5, 16, 3, 3)})
    with pytest.raises(ValueError, match=r"shape mismatch for 'layer3.0.conv1.weight'"):
        torch_model.torchvision_resnet18_to_encoder(bad, variables)
    missing = {k: v for k, v in state.items() if k != "layer2.0.downsample.1.running_var"}
    with pytest.raises(ValueError, match=r"layer2.0.downsample.1.running_var"):
        torch_model.torchvision_resnet18_to_encoder(missing, variables)
    with pytest.raises(ValueError, match=r"unknown key 'layer1.0.conv3.weight'"):
        torch_model.torchvision_resnet18_to_encoder(
            dict(state, **{"layer1.0.conv3.weight": torch.zeros(1)}), variables)


def test_convert_export_and_import(converted, tmp_path):
    cfg, variables, module = converted
    run_dir.save_model(tmp_path / "model", variables, cfg)
    reference = module.state_dict()
    convert.export_state_dict(tmp_path / "model", tmp_path / "earnet.pth", "pth")
    state = torch.load(tmp_path / "earnet.pth", weights_only=True)
    assert set(state) == set(reference)
    for key, value in reference.items():
        torch.testing.assert_close(state[key], value, rtol=0, atol=0)
    pth = tmp_path / "resnet18.pth"
    torch.save(_torchvision_layout(module), pth)
    convert.import_encoder_weights(pth, tmp_path / "model", tmp_path / "imported")
    _, loaded = run_dir.load_model(tmp_path / "imported")
    jax.tree.map(np.testing.assert_array_equal, loaded, variables)
    # The older flag does the same.
    with flagsaver.flagsaver(checkpoint=str(tmp_path / "model"), out=str(tmp_path / "flag"),
                             torchvision_resnet18=str(pth)):
        convert.main([])
    _, loaded = run_dir.load_model(tmp_path / "flag")
    jax.tree.map(np.testing.assert_array_equal, loaded, variables)


def test_load_pretrained_encoder_resnet18(converted, tmp_path, monkeypatch):
    _, variables, module = converted
    pth = tmp_path / "resnet18.pth"
    state = _torchvision_layout(module)
    state["layer1.0.bn1.running_var"] = state["layer1.0.bn1.running_var"] * 2
    torch.save(state, pth)
    out = torch_model.load_pretrained_encoder(str(pth), variables, "resnet18")
    np.testing.assert_array_equal(out["batch_stats"]["encoder"]["layer1_0"]["bn1"]["var"],
                                  state["layer1.0.bn1.running_var"].numpy())
    with pytest.raises(ValueError, match="unknown encoder 'vgg'"):
        torch_model.load_pretrained_encoder(str(pth), variables, "vgg")

    def offline(*args, **kwargs):
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
    with pytest.raises(OSError, match=r"resnet18-f37072fd.pth.*local \.pth path"):
        torch_model.load_pretrained_encoder("imagenet", variables, "resnet18")


def test_convert_cli_writes_safetensors(converted, tmp_path):
    pytest.importorskip("safetensors")
    from safetensors.torch import load_file

    cfg, variables, module = converted
    run_dir.save_model(tmp_path / "model", variables, cfg)
    out = tmp_path / "earnet.safetensors"
    subprocess.run([sys.executable, "-m", "earnet_jax.torch.convert", "--checkpoint",
                    str(tmp_path / "model"), "--out", str(out)], check=True, capture_output=True)
    state = load_file(out)
    reference = module.state_dict()
    assert set(state) == set(reference)
    for key, value in reference.items():
        torch.testing.assert_close(state[key], value, rtol=0, atol=0)
