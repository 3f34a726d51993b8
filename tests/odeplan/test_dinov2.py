"""The DINOv2 backbone on tiny randomly initialised models the tests save themselves."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

from odeplan import UsageError
from odeplan.backbones.dinov2 import IMAGENET_MEAN, IMAGENET_STD, Dinov2Backbone
from odeplan.backbones.images import PixelBackboneRef, backbone_kind, pixel_episodes

transformers = pytest.importorskip("transformers")  # in the dev and dinov2 extras: CI has it

TINY = {"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64,
        "patch_size": 4, "image_size": 64}  # fmt: skip


def save_tiny(path, registers: int = 4):
    torch.manual_seed(0)
    if registers:
        config = transformers.Dinov2WithRegistersConfig(**TINY, num_register_tokens=registers)
        model = transformers.Dinov2WithRegistersModel(config)
    else:
        model = transformers.Dinov2Model(transformers.Dinov2Config(**TINY))
    model.save_pretrained(path)
    return model.eval()


@pytest.mark.parametrize("registers", [4, 0])
def test_patch_tokens_drop_class_and_register_tokens(tmp_path, registers):
    model = save_tiny(tmp_path / "dino", registers)
    bb = Dinov2Backbone(tmp_path / "dino")
    assert bb.tokens == (256, 32) and bb.resolution == 64  # 16×16 patches of 4 px
    images = torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8)  # resized up to 64×64
    tokens = bb.encode(images)
    assert tokens.shape == (3, 256, 32) and tokens.dtype == torch.float32
    with torch.no_grad():
        full = model(pixel_values=bb.pixels(images)).last_hidden_state
    assert full.shape[1] == 256 + 1 + registers
    torch.testing.assert_close(tokens, full[:, 1 + registers :])
    assert not torch.allclose(tokens[:, 0], full[:, 0])  # the class token is not among them


def test_input_is_imagenet_normalised(tmp_path):
    save_tiny(tmp_path / "dino")
    bb = Dinov2Backbone(tmp_path / "dino")
    grey = torch.full((1, 64, 64, 3), 128, dtype=torch.uint8)
    x = bb.pixels(grey)
    expected = (128 / 255 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    torch.testing.assert_close(x[0, :, 10, 10], expected)
    with pytest.raises(UsageError, match=r"images must be \(B, H, W, 3\)"):
        bb.encode(torch.zeros(64, 64, 3, dtype=torch.uint8))


def test_missing_or_wrong_directory_says_how_to_provide_one(tmp_path, monkeypatch):
    with pytest.raises(UsageError, match=r"no DINOv2 model at .*nowhere.*save_pretrained"):
        Dinov2Backbone(tmp_path / "nowhere")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(UsageError, match="is not a saved DINOv2 model"):
        Dinov2Backbone(tmp_path / "other")
    with pytest.raises(UsageError, match="is not an image backbone"):
        backbone_kind(tmp_path / "other")
    save_tiny(tmp_path / "dino")
    monkeypatch.setitem(sys.modules, "transformers", None)  # as if the extra were not installed
    with pytest.raises(UsageError, match=r"pip install -e \"\.\[dinov2\]\""):
        Dinov2Backbone(tmp_path / "dino")


def test_world_model_trains_on_cached_dinov2_features_and_checks_the_weights(tmp_path):
    from odeplan.cli import main
    from odeplan.world import ODEWorld
    from sims.runs import collect

    data = tmp_path / "reach.hdf5"
    collect("reach", 3, data, image_size=16, progress=False)
    save_tiny(tmp_path / "dino")
    assert backbone_kind(tmp_path / "dino") == "dinov2"
    net, tokens, stamps = pixel_episodes(data, tmp_path / "dino")
    assert tokens[0].shape == (len(stamps[0]), 256, 32)
    assert len(list((tmp_path / "reach.hdf5.features").glob("*.npz"))) == 1
    run = tmp_path / "run"
    argv = ["train", "--data", str(data), "--out", str(run), "--obs", "pixels", "--backbone", str(tmp_path / "dino")]
    assert main([*argv, "--size", "ci", "--steps", "6", "--quiet"]) == 0
    config = json.loads((run / "checkpoint" / "config.json").read_text())
    assert config["backbone"]["kind"] == "dinov2" and config["model"]["tokens"] == [256, 32]
    result = json.loads((run / "eval.json").read_text())
    assert np.isfinite(result["model_16"]) and "psnr_16" not in result  # no pixel decoder: feature space only
    world = ODEWorld.load(run / "checkpoint")
    frames = np.zeros((2, 16, 16, 3), dtype=np.uint8)
    s = world.tokens({"agentview_rgb": frames})
    torch.testing.assert_close(s, net.encode(torch.from_numpy(frames)))
    assert world.predict(s, s, torch.tensor([0.0, 0.1])).shape == (2, 2, 256, 32)
    assert PixelBackboneRef(tmp_path / "dino").hash == config["backbone"]["hash"]
    predict = ["predict", "--checkpoint", str(run / "checkpoint"), "--data", str(data), "--frames", "6"]
    assert main([*predict, "--out", str(tmp_path / "p")]) == 0  # no decoder: the latent plot only
    assert (tmp_path / "p" / "latents.png").exists() and not (tmp_path / "p" / "predict.mp4").exists()
    save_tiny(tmp_path / "dino", registers=2)  # other weights in the same folder
    with pytest.raises(UsageError, match="not the one this model was trained with"):
        ODEWorld.load(run / "checkpoint")
