"""World model: loss terms and metrics, preprocessing, open-loop video, diagnostics, the Hydra configs."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from btrl.errors import ConfigError
from btrl.objectives import (
    BarlowTwinsObjective,
    InfoNCEObjective,
    ReconstructionObjective,
    collapse_metrics,
)
from btrl.world_model import ConvDecoder, ConvEncoder, WorldModel

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = {"cnn_depth": 4, "deter": 16, "stoch": 8, "hidden": 16, "reward_units": 16, "reward_layers": 1}
OBJECTIVES = {
    "dreamer": functools.partial(ReconstructionObjective, depth=4),
    "cvrl": functools.partial(InfoNCEObjective, dim=8, feat_units=8, embed_units=8),
    "btrl": functools.partial(BarlowTwinsObjective, proj_dim=16, proj_units=8),
}


def make_batch(B: int = 3, T: int = 6, size: int = 32, A: int = 2) -> dict[str, torch.Tensor]:
    """A replay-layout batch with an episode start in the middle of one sequence."""
    g = torch.Generator().manual_seed(0)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[0, T // 2] = True
    return {"obs": torch.randint(0, 256, (B, T, size, size, 3), dtype=torch.uint8, generator=g),
            "action": torch.rand(B, T, A, generator=g) * 2 - 1, "reward": torch.rand(B, T, generator=g),
            "is_first": is_first}


@pytest.mark.parametrize("name", sorted(OBJECTIVES))
def test_loss_terms_metrics_and_gradients(name: str) -> None:
    torch.manual_seed(0)
    model = WorldModel((32, 32, 3), 2, OBJECTIVES[name], **TINY)
    assert set(model.scales) == {"objective", "reward", "kl"}
    assert model.scales["objective"] == model.objective.weight
    assert any(p is next(model.objective.parameters()) for p in model.parameters())  # joins the optimizer
    loss, metrics, post = model.loss(make_batch())
    assert loss.dim() == 0 and loss.requires_grad
    assert post.shape == (3, 6) and post.feat.shape == (3, 6, model.feat_dim)
    for key in ("loss/objective", "loss/reward", "loss/kl", "loss/model", "world_model/kl",
                "world_model/prior_entropy", "world_model/post_entropy"):
        assert key in metrics
    assert all(v.dim() == 0 and not v.requires_grad for v in metrics.values())
    assert all(k.split("/")[0] in {"loss", "world_model", "objective"} for k in metrics)
    expected = sum(model.scales[k] * metrics[f"loss/{k}"] for k in model.scales)
    torch.testing.assert_close(metrics["loss/model"], expected)
    assert metrics["loss/kl"] >= 3.0  # free nats
    loss.backward()
    for part in (model.encoder, model.rssm, model.reward_head, model.objective):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters()), part


@pytest.mark.parametrize("name", sorted(OBJECTIVES))
def test_diagnostics_metrics_and_images(name: str) -> None:
    torch.manual_seed(0)
    model = WorldModel((32, 32, 3), 2, OBJECTIVES[name], **TINY)
    _, metrics, _ = model.loss(make_batch(), diagnostics=True)
    for part in ("embed", "feat"):
        for stat in ("effective_rank", "dead_dims", "mean_abs_corr"):
            assert f"diagnostics/{part}/{stat}" in metrics
    assert 1 <= metrics["diagnostics/feat/effective_rank"] <= model.feat_dim
    images = {k: v for k, v in metrics.items() if k.startswith("image/")}
    assert len(images) == (0 if name == "cvrl" else 1)
    for image in images.values():
        assert image.dim() == 3 and image.dtype == torch.float32 and 0 <= image.min() <= image.max() <= 1
    scalars = {k: v for k, v in metrics.items() if not k.startswith("image/")}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in scalars.values())
    # Not recording outside logging steps: no images are kept.
    _, metrics, _ = model.loss(make_batch())
    assert not any(k.startswith(("image/", "diagnostics/")) for k in metrics)


def test_collapse_metrics_on_known_matrices() -> None:
    g = torch.Generator().manual_seed(0)
    iso = torch.randn(4000, 32, generator=g)
    m = collapse_metrics(iso, "x")
    assert m["x/effective_rank"] > 0.9 * 32 and m["x/dead_dims"] == 0 and m["x/mean_abs_corr"] < 0.05
    rank1 = torch.randn(500, 1, generator=g) * torch.randn(1, 32, generator=g)
    m = collapse_metrics(rank1, "x")
    assert m["x/effective_rank"] < 1.05 and m["x/mean_abs_corr"] > 0.99
    dead = iso.clone()
    dead[:, :5] = 0.25
    assert collapse_metrics(dead, "x")["x/dead_dims"] == 5


def test_preprocess_layout_and_range() -> None:
    model = WorldModel((32, 32, 3), 2, OBJECTIVES["cvrl"], **TINY)
    obs = torch.zeros(2, 32, 32, 3, dtype=torch.uint8)
    obs[0, 1, 2, 0] = 255
    x = model.preprocess(obs)
    assert x.shape == (2, 3, 32, 32) and x.dtype == torch.float32
    assert x[0, 0, 1, 2] == 0.5 and x.min() == -0.5
    torch.testing.assert_close(model.preprocess(obs.permute(0, 3, 1, 2)), x)  # (3, H, W) input too
    assert WorldModel((3, 32, 32), 2, OBJECTIVES["cvrl"], **TINY).obs_shape == (3, 32, 32)


def test_open_loop_prediction_video() -> None:
    torch.manual_seed(0)
    model = WorldModel((32, 32, 3), 2, OBJECTIVES["dreamer"], **TINY)
    video = model.open_loop_prediction(make_batch(B=2, T=8), context=3)
    assert video.shape == (2, 8, 3, 32, 96) and 0 <= video.min() <= video.max() <= 1
    truth = make_batch(B=2, T=8)["obs"].permute(0, 1, 4, 2, 3).float() / 255
    torch.testing.assert_close(video[..., :32], truth)
    assert model.open_loop_prediction(make_batch(B=2, T=8), context=3, horizon=2).shape[1] == 5
    assert WorldModel((32, 32, 3), 2, OBJECTIVES["cvrl"], **TINY).open_loop_prediction(make_batch()) is None


@pytest.mark.parametrize("size", [64, 32])
def test_decoder_first_layer_as_matmul_equals_the_transposed_conv(size: int) -> None:
    torch.manual_seed(0)
    decoder = ConvDecoder(10, 4, size=size)
    for p in decoder.parameters():  # nonzero biases too, so the bias placement is checked
        torch.nn.init.normal_(p, std=0.3)
    feat = torch.randn(6, 10)
    x = decoder.fc(feat)
    reference = decoder.net(x.reshape(6, -1, 1, 1).contiguous())  # every layer as a module call, NCHW
    torch.testing.assert_close(decoder(feat), reference, rtol=1e-5, atol=1e-5)


def test_networks_sizes_64_and_32_px() -> None:
    assert ConvEncoder(32).out_dim == 1024  # Dreamer v1
    assert ConvEncoder(32)(torch.zeros(2, 5, 3, 64, 64)).shape == (2, 5, 1024)
    enc32 = ConvEncoder(8, size=32)
    assert enc32(torch.zeros(4, 3, 32, 32)).shape == (4, enc32.out_dim)
    assert ConvDecoder(10, 4, size=64)(torch.zeros(2, 3, 10)).shape == (2, 3, 3, 64, 64)
    assert ConvDecoder(10, 4, size=32)(torch.zeros(7, 10)).shape == (7, 3, 32, 32)
    with pytest.raises(ConfigError):
        ConvDecoder(10, 4, size=48)
    with pytest.raises(ConfigError):
        ConvEncoder(0)


@pytest.mark.parametrize("kwargs", [{"cnn_depth": 0}, {"deter": 0}, {"free_nats": -1.0}, {"kl_scale": -1.0}])
def test_bad_world_model_arguments(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        WorldModel((32, 32, 3), 2, OBJECTIVES["cvrl"], **{**TINY, **kwargs})


@pytest.mark.parametrize("model_name", ["tiny", "small", "dreamer_v1"])
@pytest.mark.parametrize("objective_name", ["dreamer", "cvrl", "btrl"])
def test_configs_compose_and_build(model_name: str, objective_name: str) -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(overrides=[f"+model={model_name}", f"+objective={objective_name}"])
    if model_name != "tiny":
        assert cfg.model.cnn_depth >= 16
        return  # building the big ones costs more time than it tests
    model = instantiate(cfg.model)(obs_shape=(64, 64, 3), action_dim=2, objective=instantiate(cfg.objective))
    assert isinstance(model, WorldModel)
    if objective_name == "dreamer":
        assert model.objective.decoder.net[-1].in_channels == cfg.model.cnn_depth  # interpolated depth
    if objective_name == "btrl":
        assert model.objective.weight == 0.001 and model.objective.lambd == 0.01
    loss, _, _ = model.loss(make_batch(B=2, T=3, size=64))
    assert torch.isfinite(loss)
