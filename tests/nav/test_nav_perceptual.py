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
