"""Perceptual distances: EfficientNet-Lite0 LPIPS-style and LPIPS-AlexNet loaded from (locally generated)
files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.nav.errors import NavInputError, WeightsFileError
from pipeline.nav.perceptual import EfficientNetPerceptual, LpipsAlex, SsimDistance


def _image(seed: int = 0, h: int = 48, w: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w] / 20.0
    ph = np.random.default_rng(seed).uniform(0, 3, 3)
    return (
        np.stack([np.sin(3 * xx + yy + ph[0]), np.cos(5 * yy + ph[1]), np.sin(4 * xx * yy + ph[2])], -1) * 0.4
        + 0.5
    )


def _corrupted(img: np.ndarray, levels: tuple[float, ...]) -> np.ndarray:
    rng = np.random.default_rng(7)
    noise = rng.normal(size=img.shape)
    return np.stack([np.clip(img + s * noise, 0, 1) for s in levels])


def _check_metric(metric: EfficientNetPerceptual | LpipsAlex | SsimDistance) -> None:
    img = _image()
    levels = (0.0, 0.03, 0.1, 0.3)
    d = metric.distance(img, _corrupted(img, levels))
    assert d.shape == (4,)
    assert abs(d[0]) < 1e-6
    assert np.all(np.diff(d) > 0), f"distance must grow with corruption: {d}"
    other = _image(seed=3)
    ab = metric.distance(img, other[None])[0]
    ba = metric.distance(other, img[None])[0]
    assert ab > 0 and ab == pytest.approx(ba, rel=1e-5)
    # batching does not change values
    batch = metric.distance(img, np.stack([other, img, _corrupted(img, (0.1,))[0]]))
    np.testing.assert_allclose(batch, [ab, 0.0, d[2]], atol=1e-5)


def test_lite0_distance_properties(lite0: EfficientNetPerceptual) -> None:
    _check_metric(lite0)
    img = _image()
    u8 = np.round(img * 255).astype(np.uint8)
    np.testing.assert_allclose(lite0.distance(u8, u8[None]), 0.0, atol=1e-6)
    assert lite0.distance(img, u8[None])[0] < 1e-3  # uint8 is read as [0, 255]


def test_lite0_descriptor_retrieves_itself(lite0: EfficientNetPerceptual, render_poses) -> None:
    poses = np.array(
        [[0.0, 0.0, 0.0], [0.0, 0.0, 1.6], [1.0, -1.0, 3.1], [-1.5, 1.0, -1.6], [1.5, 1.5, -0.8]]
    )
    imgs = render_poses(poses)
    desc = lite0.descriptor(imgs)
    assert desc.shape == (5, 1888)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-9)
    for i in range(5):
        q = lite0.descriptor(_corrupted(imgs[i], (0.02,)))[0]
        assert int(np.argmax(desc @ q)) == i


def test_lite0_scores_each_target_as_a_fresh_metric_would(lite0: EfficientNetPerceptual) -> None:
    """The last target's encoding is kept between calls: alternating targets (and a target edited in place)
    must still give a fresh metric's values."""
    a, b = _image(1), _image(2)
    imgs = _corrupted(_image(3), (0.0, 0.1))
    first = [lite0.distance(t, imgs) for t in (a, b, a)]
    for t, d in zip((a, b, a), first, strict=True):
        np.testing.assert_array_equal(d, EfficientNetPerceptual(lite0.cfg).distance(t, imgs))
    np.testing.assert_array_equal(first[0], first[2])
    assert not np.array_equal(first[0], first[1])
    edited = a.astype(np.float32)
    lite0.distance(edited, imgs)
    edited[10:20] = 0.0
    fresh = EfficientNetPerceptual(lite0.cfg).distance(edited, imgs)
    np.testing.assert_array_equal(lite0.distance(edited, imgs), fresh)
    assert not np.array_equal(lite0.distance(edited, imgs), first[0])


@pytest.mark.parametrize("size", [(128, 224), (32, 64)])
def test_lite0_channels_last_agrees_with_the_nchw_network(size: tuple[int, int]) -> None:
    """The channels-last network (the default, faster on CPU) computes the NCHW network's distances, features
    and descriptors, to float rounding."""
    from pipeline.nav.perceptual import PerceptualConfig

    cl, nchw = (EfficientNetPerceptual(PerceptualConfig(size=size, channels_last=c)) for c in (True, False))
    assert cl.net is not nchw.net and cl.net._conv_stem.weight.is_contiguous(memory_format=torch.channels_last)
    imgs = np.stack([_image(s) for s in range(5)])
    np.testing.assert_allclose(cl.distance(imgs[0], imgs), nchw.distance(imgs[0], imgs), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cl.descriptor(imgs), nchw.descriptor(imgs), atol=1e-6)
    for f, g in zip(cl.features(imgs), nchw.features(imgs), strict=True):
        assert f.is_contiguous()
        torch.testing.assert_close(f, g, rtol=1e-4, atol=1e-5)


def test_lite0_rejects_bad_images(lite0: EfficientNetPerceptual) -> None:
    with pytest.raises(NavInputError, match="images"):
        lite0.distance(_image(), np.zeros((2, 48, 64)))
    with pytest.raises(NavInputError, match="target"):
        lite0.distance(np.stack([_image(), _image()]), _image()[None])


def _alexnet_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """torchvision AlexNet layout, random weights; the (ignored) classifier keys are kept small."""
    g = torch.Generator().manual_seed(seed)
    shapes = {
        "features.0": (64, 3, 11, 11),
        "features.3": (192, 64, 5, 5),
        "features.6": (384, 192, 3, 3),
        "features.8": (256, 384, 3, 3),
        "features.10": (256, 256, 3, 3),
        "classifier.1": (8, 16),
        "classifier.6": (10, 8),
    }
    state: dict[str, torch.Tensor] = {}
    for name, shp in shapes.items():
        fan_in = int(np.prod(shp[1:]))
        state[f"{name}.weight"] = torch.randn(shp, generator=g) * (2.0 / fan_in) ** 0.5
        state[f"{name}.bias"] = torch.randn(shp[0], generator=g) * 0.01
    return state


def _lin_state(seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        f"lin{i}.model.1.weight": torch.rand((1, c, 1, 1), generator=g) * 0.1
        for i, c in enumerate(LpipsAlex.CHANNELS)
    }


@pytest.fixture(scope="module")
def lpips_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("lpips")
    trunk, lin = d / "alexnet.pth", d / "alex_lin.pth"
    torch.save(_alexnet_state(), trunk)
    torch.save(_lin_state(), lin)
    return trunk, lin


def test_lpips_alex_loads_files_and_behaves(lpips_files: tuple[Path, Path]) -> None:
    trunk, lin = lpips_files
    model = LpipsAlex.from_files(trunk, lin)
    saved = torch.load(trunk, weights_only=True)
    assert torch.equal(model.net.features[8].weight, saved["features.8.weight"])
    assert torch.equal(model.lin3.model[1].weight, torch.load(lin, weights_only=True)["lin3.model.1.weight"])
    _check_metric(model)
    # the heads are used: doubling every head weight doubles the distance
    state = {k: 2 * v for k, v in _lin_state().items()}
    lin2 = trunk.parent / "alex_lin_x2.pth"
    torch.save(state, lin2)
    doubled = LpipsAlex.from_files(trunk, lin2)
    a, b = _image(0), _image(4)[None]
    assert doubled.distance(a, b)[0] == pytest.approx(2 * model.distance(a, b)[0], rel=1e-5)


def test_lpips_loader_rejects_wrong_files(lpips_files: tuple[Path, Path], tmp_path: Path) -> None:
    trunk, lin = lpips_files
    bad = _alexnet_state()
    bad["features.3.weight"] = bad["features.3.weight"][:, :32]
    torch.save(bad, tmp_path / "bad_trunk.pth")
    with pytest.raises(WeightsFileError, match=r"bad_trunk\.pth.*features\.3\.weight.*shape"):
        LpipsAlex.from_files(tmp_path / "bad_trunk.pth", lin)
    heads = _lin_state()
    heads["lin2.model.1.weight"] = torch.zeros(1, 256, 1, 1)
    torch.save(heads, tmp_path / "bad_lin.pth")
    with pytest.raises(WeightsFileError, match=r"lin2\.model\.1\.weight"):
        LpipsAlex.from_files(trunk, tmp_path / "bad_lin.pth")
    del heads["lin2.model.1.weight"]
    torch.save(heads, tmp_path / "missing_lin.pth")
    with pytest.raises(WeightsFileError, match="missing"):
        LpipsAlex.from_files(trunk, tmp_path / "missing_lin.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsFileError, match="junk"):
        LpipsAlex.from_files(tmp_path / "junk.pth", lin)
    with pytest.raises(WeightsFileError, match="not found"):
        LpipsAlex.from_files(tmp_path / "nope.pth", lin)


def test_ssim_distance_properties() -> None:
    _check_metric(SsimDistance())
    with pytest.raises(NavInputError, match="size"):
        SsimDistance().distance(_image(), _image(h=32)[None])
    small = SsimDistance(size=(24, 32))
    img = _image()
    assert (
        small.distance(img, img[None, ::2, ::2])[0] < 0.5 * small.distance(img, _image(3)[None, ::2, ::2])[0]
    )


def test_bench_perceptual_compares_the_layouts(capsys: pytest.CaptureFixture[str]) -> None:
    from tests.conftest import load_tool

    bench = load_tool("bench_perceptual")
    assert bench.main(["--sizes", "32x64", "--batch", "2", "--batches", "2", "--image", "64x36"]) == 0
    rows = [r.split("|")[1:-1] for r in capsys.readouterr().out.splitlines() if r.startswith("| 32x64")]
    assert [r[1].strip() for r in rows] == ["nchw", "channels_last"]
    assert float(rows[0][3]) == 1.0 and float(rows[1][3]) > 0 and float(rows[1][4]) < 1e-5
    assert bench.main(["--batches", "1"]) == 2
