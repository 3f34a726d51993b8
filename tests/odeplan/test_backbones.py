"""Observation backbones: the state backbone, the convolutional autoencoder, feature caching."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from odeplan import UsageError
from odeplan.backbones.conv import ConvBackbone, ConvConfig, psnr, ssim
from odeplan.backbones.state import StateBackbone


def test_state_backbone_round_trip_and_errors():
    obs = [{"a": np.random.default_rng(0).normal(3, 2, (50, 2)), "b": np.ones((50, 1))}]
    bb = StateBackbone.fit(obs, ("a", "b"))
    tokens = bb.encode(obs[0])
    assert tokens.shape == (50, 1, 3)
    assert abs(float(tokens[..., 0].mean())) < 1e-5 and abs(float(tokens[..., 0].std()) - 1) < 0.05
    np.testing.assert_allclose(bb.decode(tokens), np.concatenate([obs[0]["a"], obs[0]["b"]], 1), atol=1e-5)
    with pytest.raises(UsageError, match=r"keys \['c'\] missing"):
        StateBackbone.fit(obs, ("a", "c"))


def test_the_std_floor_keeps_a_nearly_constant_dimension_from_amplifying_noise():
    """A block's height that never moves in the demonstrations: with the floor at 1 cm (the
    default), 3 mm of noise on it is 0.3 in token units, not the 3 it is at a 1 mm floor."""
    rng = np.random.default_rng(0)
    block = np.c_[rng.normal(0.0, 0.1, 200), np.full(200, 0.02)]  # x moves, the height does not
    obs = {"ee_pos": rng.normal(0.0, 0.1, (200, 3)), "object_state": block}
    tight = StateBackbone.fit([obs], ("ee_pos", "object_state"), std_floor=1e-3)
    floored = StateBackbone.fit([obs], ("ee_pos", "object_state"))
    assert tight.std[-1] == pytest.approx(1e-3) and floored.std[-1] == pytest.approx(0.01)
    np.testing.assert_allclose(floored.std[:4], tight.std[:4])  # dimensions that move are unchanged
    sigma = floored.token_noise(obs, {"object_state": 0.003})
    np.testing.assert_allclose(sigma[:3], 0.0)
    np.testing.assert_allclose(sigma[3:], 0.003 / floored.std[3:], rtol=1e-6)
    assert sigma[-1] == pytest.approx(0.3)
    with pytest.raises(UsageError, match="std_floor"):
        StateBackbone.fit([obs], ("ee_pos",), std_floor=0.0)
    with pytest.raises(UsageError, match="joint_states"):
        floored.token_noise(obs, {"joint_states": 0.005})


def test_conv_backbone_shapes_and_input_check():
    net = ConvBackbone(ConvConfig(image_size=16, channels=4, width=8))
    images = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8)
    tokens = net.encode(images)
    assert tokens.shape == (3, 4, 4) and net.tokens == (4, 4)
    assert net.decode(tokens).shape == (3, 16, 16, 3)
    with pytest.raises(UsageError, match=r"images must be \(B, 16, 16, 3\)"):
        net.encode(torch.zeros(1, 8, 8, 3, dtype=torch.uint8))
    with pytest.raises(UsageError, match="multiple of 8"):
        ConvConfig(image_size=20)


def test_image_metrics():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    assert psnr(a, a) > 90 and ssim(a, a) == pytest.approx(1.0)
    noisy = np.clip(a.astype(int) + rng.integers(-20, 21, a.shape), 0, 255).astype(np.uint8)
    assert 20 < psnr(noisy, a) < 40 and ssim(noisy, a) < ssim(a, a)


def test_backbone_training_improves_reconstruction_and_features_are_cached(tmp_path):
    from odeplan.backbones.images import pixel_episodes
    from odeplan.backbones.train_conv import train_backbone
    from sims.runs import collect

    data = tmp_path / "reach.hdf5"
    collect("reach", 3, data, image_size=16, progress=False)
    config = ConvConfig(image_size=16, channels=8, width=16)
    short = train_backbone(data, tmp_path / "bb0", config, steps=2, batch=16, progress=False)
    longer = train_backbone(data, tmp_path / "bb", config, steps=150, batch=16, progress=False)
    assert longer["ae_psnr"] > short["ae_psnr"] + 3
    _, tokens, stamps = pixel_episodes(data, tmp_path / "bb")
    assert len(tokens) == 3 and tokens[0].shape[1:] == (4, 8) and len(stamps[0]) == len(tokens[0])
    cached = list((tmp_path / "reach.hdf5.features").glob("*.npz"))
    assert len(cached) == 1
    _, again, _ = pixel_episodes(data, tmp_path / "bb")  # read back from the cache
    np.testing.assert_array_equal(again[1], tokens[1])
