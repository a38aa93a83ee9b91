"""NoMaD architecture: official key layout, parameter count, shapes, goal masking, checkpoint loading."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from pipeline.vnm.diffusion import ACTION_MIN
from pipeline.vnm.errors import CheckpointError, InputShapeError, VnmConfigError
from pipeline.vnm.model import (
    NomadConfig,
    build_model_seeded,
    count_parameters,
    load_checkpoint,
    save_checkpoint,
)

# Shapes listed in the NoMaD reference notes (section 7) for the official nomad.pth.
OFFICIAL_SHAPES = {
    "vision_encoder.obs_encoder._conv_stem.weight": (32, 3, 3, 3),
    "vision_encoder.goal_encoder._conv_stem.weight": (32, 6, 3, 3),
    "vision_encoder.obs_encoder._conv_head.weight": (1280, 320, 1, 1),
    "vision_encoder.obs_encoder._fc.weight": (1000, 1280),
    "vision_encoder.compress_obs_enc.weight": (256, 1280),
    "vision_encoder.compress_goal_enc.weight": (256, 1280),
    "vision_encoder.positional_encoding.pos_enc": (1, 5, 256),
    "vision_encoder.sa_encoder.layers.3.self_attn.in_proj_weight": (768, 256),
    "vision_encoder.sa_encoder.layers.0.linear1.weight": (1024, 256),
    "vision_encoder.sa_encoder.layers.0.linear2.weight": (256, 1024),
    "vision_encoder.sa_layer.self_attn.in_proj_weight": (768, 256),
}
OFFICIAL_KEYS = [
    "vision_encoder.obs_encoder._bn0.weight",
    "vision_encoder.obs_encoder._bn0.bias",
    "vision_encoder.obs_encoder._bn1.weight",
    "vision_encoder.obs_encoder._fc.bias",
    "vision_encoder.goal_encoder._blocks.15._project_conv.weight",
    "vision_encoder.sa_encoder.layers.3.norm2.weight",
    "vision_encoder.sa_encoder.layers.2.self_attn.out_proj.weight",
    "noise_pred_net.diffusion_step_encoder.1.weight",
    "noise_pred_net.diffusion_step_encoder.3.weight",
    "noise_pred_net.down_modules.0.0.blocks.0.block.0.weight",
    "noise_pred_net.down_modules.0.0.blocks.1.block.1.weight",
    "noise_pred_net.down_modules.0.0.cond_encoder.1.weight",
    "noise_pred_net.down_modules.0.0.residual_conv.weight",
    "noise_pred_net.down_modules.0.2.conv.weight",
    "noise_pred_net.down_modules.1.2.conv.weight",
    "noise_pred_net.mid_modules.1.blocks.1.block.0.weight",
    "noise_pred_net.up_modules.1.2.conv.weight",
    "noise_pred_net.final_conv.0.block.0.weight",
    "noise_pred_net.final_conv.1.weight",
    "dist_pred_net.network.0.weight",
    "dist_pred_net.network.2.weight",
    "dist_pred_net.network.4.bias",
]
BLOCK_PARTS = (
    "_expand_conv",
    "_bn0",
    "_depthwise_conv",
    "_bn1",
    "_se_reduce",
    "_se_expand",
    "_project_conv",
    "_bn2",
)


@pytest.fixture(scope="module")
def full_model():  # type: ignore[no-untyped-def]
    return build_model_seeded(NomadConfig(), 0).eval()


def test_full_model_official_layout(full_model) -> None:  # type: ignore[no-untyped-def]
    sd = full_model.state_dict()
    n = count_parameters(full_model)
    assert 18.5e6 < n < 19.5e6, n
    for k, shape in OFFICIAL_SHAPES.items():
        assert tuple(sd[k].shape) == shape, k
    for k in OFFICIAL_KEYS:
        assert k in sd, k
    # 16 MBConv blocks; block 0 has no expansion (expand ratio 1), the others have every part.
    for enc in ("obs_encoder", "goal_encoder"):
        blocks = {k.split(".")[3] for k in sd if k.startswith(f"vision_encoder.{enc}._blocks.")}
        assert blocks == {str(i) for i in range(16)}
        for part in BLOCK_PARTS:
            has0 = any(k.startswith(f"vision_encoder.{enc}._blocks.0.{part}.") for k in sd)
            assert has0 == (part not in ("_expand_conv", "_bn0"))
            assert any(k.startswith(f"vision_encoder.{enc}._blocks.7.{part}.") for k in sd)
    # GroupNorm replaced BatchNorm: no running statistics; families only under the three prefixes.
    assert not any("running_mean" in k or "num_batches_tracked" in k for k in sd)
    assert {k.split(".")[0] for k in sd} == {"vision_encoder", "noise_pred_net", "dist_pred_net"}
    assert not any(
        k.startswith("noise_pred_net.up_modules.2") or k.startswith("noise_pred_net.down_modules.2.2")
        for k in sd
    )


def test_full_model_shapes(full_model) -> None:  # type: ignore[no-untyped-def]
    obs, goal = torch.randn(2, 12, 96, 96), torch.randn(2, 3, 96, 96)
    with torch.inference_mode():
        feat = full_model.vision_encoder.obs_encoder.extract_features(obs[:, :3])
        assert feat.shape == (2, 1280, 3, 3)
        cond = full_model("vision_encoder", obs_img=obs, goal_img=goal, input_goal_mask=torch.tensor([0, 1]))
        assert cond.shape == (2, 256)
        eps = full_model(
            "noise_pred_net", sample=torch.randn(2, 8, 2), timestep=torch.tensor(9), global_cond=cond
        )
        assert eps.shape == (2, 8, 2)
        eps_b = full_model(
            "noise_pred_net", sample=torch.randn(2, 8, 2), timestep=torch.tensor([0, 5]), global_cond=cond
        )
        assert eps_b.shape == (2, 8, 2)
        assert full_model("dist_pred_net", obsgoal_cond=cond).shape == (2, 1)


def test_state_dict_round_trip_strict(full_model, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    bare = tmp_path / "nomad.pth"
    save_checkpoint(full_model, bare, with_config=False)
    loaded = load_checkpoint(bare)
    sd0, sd1 = full_model.state_dict(), loaded.state_dict()
    assert list(sd0) == list(sd1)
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    # {"model": state_dict} and DataParallel "module." prefixes are accepted too.
    wrapped = tmp_path / "wrapped.pth"
    torch.save({"model": {f"module.{k}": v for k, v in sd0.items()}}, wrapped)
    sd2 = load_checkpoint(wrapped).state_dict()
    assert all(torch.equal(sd0[k], sd2[k]) for k in sd0)


def test_checkpoint_errors(tiny_config, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    model = build_model_seeded(tiny_config, 0)
    sd = dict(model.state_dict())
    good = tmp_path / "good.pth"
    save_checkpoint(model, good)
    assert load_checkpoint(good).config == tiny_config  # config travels with our own layout
    sd_missing = {k: v for k, v in sd.items() if "dist_pred_net.network.4" not in k}
    sd_missing["vision_encoder.extra.weight"] = torch.zeros(1)
    bad = tmp_path / "bad.pth"
    torch.save({"model": sd_missing, "config": tiny_config.to_dict()}, bad)
    with pytest.raises(CheckpointError) as exc:
        load_checkpoint(bad)
    msg = str(exc.value)
    assert (
        "bad.pth" in msg and "dist_pred_net.network.4.weight" in msg and "vision_encoder.extra.weight" in msg
    )
    # Shape mismatch against an explicit config (context_size 5 -> pos_enc (1, 7, D)).
    with pytest.raises(CheckpointError, match="pos_enc"):
        load_checkpoint(good, cfg=replace(tiny_config, context_size=5))
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pth")
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.pth"):
        load_checkpoint(garbage)


def test_goal_mask_removes_goal_influence(tiny_config) -> None:  # type: ignore[no-untyped-def]
    model = build_model_seeded(tiny_config, 1).eval()
    w, h = tiny_config.image_size
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(1, 12, h, w, generator=g).expand(2, -1, -1, -1)
    goals = torch.randn(2, 3, h, w, generator=g)
    with torch.inference_mode():
        masked = model(
            "vision_encoder", obs_img=obs, goal_img=goals, input_goal_mask=torch.ones(2, dtype=torch.long)
        )
        used = model(
            "vision_encoder", obs_img=obs, goal_img=goals, input_goal_mask=torch.zeros(2, dtype=torch.long)
        )
    assert torch.allclose(masked[0], masked[1], atol=1e-5)
    assert not torch.allclose(used[0], used[1], atol=1e-4)


def test_small_config_and_validation(tiny_config) -> None:  # type: ignore[no-untyped-def]
    small = build_model_seeded(NomadConfig.small(), 0)
    assert count_parameters(small) < 0.2 * 19e6
    keys = set(small.state_dict())
    assert "vision_encoder.goal_encoder._blocks.0._depthwise_conv.weight" in keys
    assert "noise_pred_net.up_modules.1.2.conv.weight" in keys
    assert NomadConfig.from_dict(tiny_config.to_dict()) == tiny_config
    with pytest.raises(VnmConfigError, match="len_traj_pred"):
        NomadConfig(len_traj_pred=6)
    with pytest.raises(VnmConfigError, match="unknown"):
        NomadConfig.from_dict({"bogus": 1})
    with pytest.raises(VnmConfigError, match="action_min"):
        replace(tiny_config, action_min=(1.0, -1.0), action_max=(1.0, 1.0))
    kin = replace(tiny_config, action_min=(-1.0, -1.0), action_max=(1.0, 1.0))
    assert NomadConfig.from_dict(json.loads(json.dumps(kin.to_dict()))) == kin, "the range survives the file"
    old = {k: v for k, v in tiny_config.to_dict().items() if k not in ("action_min", "action_max")}
    assert NomadConfig.from_dict(old).action_min == ACTION_MIN, "a file without a range has NoMaD's"
    model = build_model_seeded(tiny_config, 0)
    with pytest.raises(InputShapeError, match="obs_img"):
        model(
            "vision_encoder",
            obs_img=torch.zeros(1, 9, 32, 32),
            goal_img=torch.zeros(1, 3, 32, 32),
            input_goal_mask=torch.zeros(1, dtype=torch.long),
        )
    with pytest.raises(InputShapeError, match="input_goal_mask"):
        model.vision_encoder(torch.zeros(1, 12, 32, 32), torch.zeros(1, 3, 32, 32), None)
    with pytest.raises(VnmConfigError, match="func_name"):
        model("bogus")


def test_seeded_build_is_deterministic(tiny_config) -> None:  # type: ignore[no-untyped-def]
    a = build_model_seeded(tiny_config, 3).state_dict()
    b = build_model_seeded(tiny_config, 3).state_dict()
    c = build_model_seeded(tiny_config, 4).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_precomputed_film_equals_forward(tiny_config) -> None:  # type: ignore[no-untyped-def]
    net = build_model_seeded(tiny_config, 2).noise_pred_net.eval()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 8, 2, generator=g)
    cond = torch.randn(tiny_config.encoding_size, generator=g)
    steps = torch.arange(9, -1, -1)
    with torch.inference_mode():
        films = net.precompute_film(steps, cond)
        assert len(films) == len(net.residual_blocks()) == 2 * 3 + 2 + 2 * 2
        for i, t in enumerate(steps.tolist()):
            ref = net(x, torch.tensor(t), cond[None].expand(5, -1))
            got = net.forward_film(x, [f[i : i + 1] for f in films])
            assert torch.allclose(ref, got, atol=1e-5)


def test_pickled_module_checkpoint_needs_opt_in(tiny_config, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    model = build_model_seeded(tiny_config, 5)
    path = tmp_path / "gnm_style.pth"
    torch.save({"model": model, "epoch": 3}, path)  # GNM/ViNT layout: a pickled module under "model"
    with pytest.raises(CheckpointError, match="allow_pickle"):
        load_checkpoint(path, cfg=tiny_config)
    loaded = load_checkpoint(path, cfg=tiny_config, allow_pickle=True)
    sd0, sd1 = model.state_dict(), loaded.state_dict()
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)


@pytest.mark.parametrize(("make", "shape"), [(NomadConfig.lite, (112, 4, 7)), (NomadConfig.lite_fine, (40, 8, 14)),
                                            (NomadConfig.lite_corr, (112, 4, 7))])
def test_lite_config_accepts_images_or_cached_features(
    tmp_path: Path, make: Callable[[], NomadConfig], shape: tuple[int, int, int]
) -> None:
    cfg = make()
    m = build_model_seeded(cfg, 0).eval()
    ve = m.vision_encoder
    c, fh, fw = ve.feature_shape
    assert (c, fh, fw) == shape and ve.trunk is not None
    assert not any(k.startswith("vision_encoder.trunk") for k in m.state_dict()), "frozen trunk in the state dict"
    assert count_parameters(m) < 3_000_000
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(2, 3 * (cfg.context_size + 1), 64, 112, generator=g)
    goal = torch.randn(2, 3, 64, 112, generator=g)
    mask = torch.zeros(2, dtype=torch.long)
    with torch.no_grad():
        from_images = m("vision_encoder", obs_img=obs, goal_img=goal, input_goal_mask=mask)
        frames = torch.cat(torch.split(obs, 3, dim=1), dim=0)
        f = ve.features(frames).reshape(cfg.context_size + 1, 2, c, fh, fw).transpose(0, 1).flatten(1, 2)
        from_feats = m("vision_encoder", obs_img=f, goal_img=ve.features(goal), input_goal_mask=mask)
        other = m("vision_encoder", obs_img=obs, goal_img=torch.roll(goal, 1, 0), input_goal_mask=mask)
    assert torch.allclose(from_images, from_feats, atol=1e-5)
    assert not torch.allclose(from_images, other, atol=1e-3), "the goal does not reach the context"
    with pytest.raises(InputShapeError, match="goal_img"):
        m("vision_encoder", obs_img=f, goal_img=goal, input_goal_mask=mask)  # features + an image
    path = tmp_path / "lite.pt"
    save_checkpoint(m, path)
    back = load_checkpoint(path)  # strict, trunk rebuilt from the shipped Lite0 weights
    assert back.config == cfg
    with torch.no_grad():
        again = back.eval()("vision_encoder", obs_img=obs, goal_img=goal, input_goal_mask=mask)
    assert torch.equal(again, from_images)


def test_seeded_lite_init_does_not_depend_on_the_process_history() -> None:
    """Building the shared frozen trunk for the first time must not shift the seeded init of the heads."""
    from pipeline.vnm import frozen

    cfg = NomadConfig.lite()
    saved = dict(frozen._TRUNKS)
    frozen._TRUNKS.clear()
    try:
        first = build_model_seeded(cfg, 0).state_dict()  # builds the trunk
        again = build_model_seeded(cfg, 0).state_dict()  # reuses it
    finally:
        frozen._TRUNKS.update(saved)
    assert all(torch.equal(first[k], again[k]) for k in first)


def test_correlation_volume_finds_the_goal_s_shift() -> None:
    """A goal whose features are the current frame's moved k cells sideways peaks at shift k in every cell that
    sees it; the head's token depends on the goal."""
    from pipeline.vnm.frozen import CorrTokenHead

    head = CorrTokenHead((8, 4, 7), 16)
    assert (head.max_dx, head.max_dy) == (3, 1)
    g = torch.Generator().manual_seed(0)
    f = torch.randn(2, 8, 4, 7, generator=g)
    for k in (-2, 0, 1, 3):
        goal = torch.zeros_like(f)
        if k >= 0:
            goal[..., k:] = f[..., : 7 - k]
        else:
            goal[..., :k] = f[..., -k:]
        vol = head.volume(f, goal)  # (2, 3 * 7, 4, 7): row-major over (dy, dx)
        assert vol.shape == (2, 21, 4, 7)
        cols = range(max(0, -k), min(7, 7 - k))  # cells whose match lies inside the goal map
        best = vol.argmax(1)[..., list(cols)]
        assert bool((best == 1 * 7 + 3 + k).all()), k  # dy = 0, dx = k
        assert torch.allclose(vol[:, 7 + 3 + k][..., list(cols)], torch.ones(2, 4, len(cols)), atol=1e-5)
    assert not torch.allclose(head(f, f), head(f, torch.roll(f, 1, -1)))


def test_goal_corr_needs_the_frozen_encoder() -> None:
    with pytest.raises(VnmConfigError, match="goal_corr"):
        NomadConfig(goal_corr=True)
    m = build_model_seeded(NomadConfig.lite_corr(), 0)
    assert any(k.startswith("vision_encoder.goal_corr_encoder.") for k in m.state_dict())
    assert not any(k.startswith("vision_encoder.goal_corr_encoder.")
                   for k in build_model_seeded(NomadConfig.lite(), 0).state_dict())


def test_frozen_trunk_keeps_the_nchw_network_of_the_shipped_checkpoint() -> None:
    """The VNM's frozen Lite0 trunk stays NCHW when the pose search's perceptual network runs channels-last: the
    layouts round differently (~1e-5 in these features), and the shipped checkpoint's closed-loop results were
    measured with the NCHW features."""
    from pipeline.nav.perceptual import EfficientNetPerceptual, PerceptualConfig
    from pipeline.vnm.frozen import FrozenLite0Trunk

    trunk = FrozenLite0Trunk((64, 36), 4)
    assert not trunk.net._conv_stem.weight.is_contiguous(memory_format=torch.channels_last)
    search = EfficientNetPerceptual(PerceptualConfig(size=(36, 64)))
    assert search.net is not trunk.net
    assert search.net._conv_stem.weight.is_contiguous(memory_format=torch.channels_last)
