"""PLY checkpoints: exact round trip, external graphdeco/Splatfacto layouts, malformed files, compact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.splat.model import SH_C0, GaussianModel, GaussianModelError, init_from_points, num_sh_bases
from pipeline.splat.ply import (
    PlyFormatError,
    compact_bytes,
    decode_compact,
    ply_bytes,
    ply_property_names,
    read_compact,
    read_ply,
    storage_report,
    write_compact,
    write_ply,
)


def random_model(n: int, sh_degree: int, seed: int) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    k = num_sh_bases(sh_degree)
    return GaussianModel(
        means=torch.randn(n, 3, generator=g) * 3.0,
        log_scales=torch.randn(n, 3, generator=g) - 4.0,
        quats=torch.randn(n, 4, generator=g),
        opacity_logits=torch.randn(n, generator=g) * 2.0,
        sh0=torch.randn(n, 1, 3, generator=g),
        shN=torch.randn(n, k - 1, 3, generator=g) * 0.3,
    )


def write_external_ply(
    path: Path, model: GaussianModel, *, extra: bool, endian: str = "<", rgb_mode: bool = False
) -> None:
    """Write a PLY the way graphdeco's plyfile-based save_ply does, independent of our writer.

    Property order and types follow graphdeco; ``extra`` adds properties that external exporters emit and that
    must be ignored (a double, a uchar colour and an int), plus a trailing face element.
    """
    n = model.num_gaussians
    k1 = model.shN.shape[1]
    fields: list[tuple[str, str]] = [(c, "f4") for c in ("x", "y", "z", "nx", "ny", "nz")]
    cols: dict[str, np.ndarray] = {}
    m = model.means.numpy()
    for j, c in enumerate("xyz"):
        cols[c] = m[:, j]
    for c in ("nx", "ny", "nz"):
        cols[c] = np.zeros(n, np.float32)
    if rgb_mode:
        rgb = np.clip(np.rint((model.sh0[:, 0].numpy() * SH_C0 + 0.5) * 255), 0, 255).astype(np.uint8)
        for j, c in enumerate(("red", "green", "blue")):
            fields.append((c, "u1"))
            cols[c] = rgb[:, j]
    else:
        for j in range(3):
            fields.append((f"f_dc_{j}", "f4"))
            cols[f"f_dc_{j}"] = model.sh0[:, 0, j].numpy()
    # graphdeco: features_rest (N, 3, K-1) flattened channel-major.
    rest = model.shN.numpy().transpose(0, 2, 1).reshape(n, 3 * k1)
    for j in range(3 * k1):
        fields.append((f"f_rest_{j}", "f4"))
        cols[f"f_rest_{j}"] = rest[:, j]
    fields.append(("opacity", "f4"))
    cols["opacity"] = model.opacity_logits.numpy()
    if extra:
        fields.append(("confidence", "f8"))
        cols["confidence"] = np.linspace(0, 1, n)
    for j in range(3):
        fields.append((f"scale_{j}", "f4"))
        cols[f"scale_{j}"] = model.log_scales[:, j].numpy()
    for j in range(4):
        fields.append((f"rot_{j}", "f4"))
        cols[f"rot_{j}"] = model.quats[:, j].numpy()
    if extra:
        fields += [("segment", "u1"), ("frame_id", "i4")]
        cols["segment"] = (np.arange(n) % 7).astype(np.uint8)
        cols["frame_id"] = np.arange(n, dtype=np.int32)
    dtype = np.dtype([(name, endian + t) for name, t in fields])
    arr = np.empty(n, dtype=dtype)
    for name, _ in fields:
        arr[name] = cols[name]
    ply_t = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int"}
    fmt = "binary_little_endian" if endian == "<" else "binary_big_endian"
    lines = ["ply", f"format {fmt} 1.0", "comment exported by a test", f"element vertex {n}"]
    lines += [f"property {ply_t[t]} {name}" for name, t in fields]
    if extra:
        lines += ["element camera 1", "property float fx"]
    lines.append("end_header")
    body = arr.tobytes()
    if extra:
        body += np.array([500.0], dtype=endian + "f4").tobytes()
    path.write_bytes(("\n".join(lines) + "\n").encode() + body)


def assert_models_equal(a: GaussianModel, b: GaussianModel) -> None:
    for name, t in a.tensors().items():
        u = b.tensors()[name]
        assert t.shape == u.shape, name
        assert t.dtype == u.dtype == torch.float32, name
        # Bit-identical, NaN payloads included.
        assert torch.equal(t.view(torch.int32), u.view(torch.int32)), name


@pytest.mark.parametrize("sh_degree", [0, 1, 3])
def test_ply_round_trip_is_exact_in_tensors_and_bytes(tmp_path: Path, sh_degree: int) -> None:
    model = random_model(257, sh_degree, seed=sh_degree)
    p1 = tmp_path / "a.ply"
    n_bytes = write_ply(model, p1)
    assert n_bytes == p1.stat().st_size
    back = read_ply(p1)
    assert_models_equal(model, back)
    assert back.sh_degree == sh_degree
    p2 = tmp_path / "b.ply"
    write_ply(back, p2)
    assert p1.read_bytes() == p2.read_bytes()
    header_end = p1.read_bytes().index(b"end_header\n") + len(b"end_header\n")
    assert n_bytes - header_end == 257 * 4 * len(ply_property_names(sh_degree))


def test_ply_round_trip_keeps_special_values(tmp_path: Path) -> None:
    model = random_model(5, 1, seed=3)
    model.means[0, 0] = float("nan")
    model.opacity_logits[1] = float("inf")
    model.log_scales[2, 1] = -0.0
    model.sh0[3, 0, 2] = 1e-42  # subnormal float32
    write_ply(model, tmp_path / "s.ply")
    assert_models_equal(model, read_ply(tmp_path / "s.ply"))


def test_ply_header_is_graphdeco_layout() -> None:
    model = random_model(3, 3, seed=1)
    data = ply_bytes(model)
    header = data[: data.index(b"end_header")].decode().splitlines()
    props = [line.split()[2] for line in header if line.startswith("property")]
    assert all(line.split()[1] == "float" for line in header if line.startswith("property"))
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[9:54] == [f"f_rest_{i}" for i in range(45)]
    assert props[54:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert header[1] == "format binary_little_endian 1.0"
    # f_rest is channel-major: property f_rest_15 is the G channel of coefficient 1 = shN[:, 0, 1].
    rec = np.frombuffer(data[data.index(b"end_header\n") + 11 :], dtype="<f4").reshape(3, 62)
    assert rec[1, 9 + 15] == model.shN[1, 0, 1].item()
    assert rec[1, 9 + 1] == model.shN[1, 1, 0].item()
    assert rec[2, 54] == model.opacity_logits[2].item()


@pytest.mark.parametrize("sh_degree", [0, 3])
def test_external_graphdeco_ply_import(tmp_path: Path, sh_degree: int) -> None:
    model = random_model(40, sh_degree, seed=10 + sh_degree)
    path = tmp_path / "ext.ply"
    write_external_ply(path, model, extra=True)
    back = read_ply(path)
    assert back.sh_degree == sh_degree
    assert_models_equal(model, back)


def test_external_big_endian_import(tmp_path: Path) -> None:
    model = random_model(9, 2, seed=5)
    path = tmp_path / "be.ply"
    write_external_ply(path, model, extra=False, endian=">")
    assert_models_equal(model, read_ply(path))


def test_splatfacto_rgb_colour_mode_import(tmp_path: Path) -> None:
    model = random_model(20, 0, seed=6)
    model.sh0.clamp_(-1.7, 1.7)  # colours inside [0, 1]
    path = tmp_path / "rgb.ply"
    write_external_ply(path, model, extra=False, rgb_mode=True)
    back = read_ply(path)
    rgb_in = model.sh0 * SH_C0 + 0.5
    rgb_out = back.sh0 * SH_C0 + 0.5
    assert torch.allclose(rgb_in, rgb_out, atol=0.5 / 255 + 1e-6)
    assert torch.equal(back.means, model.means)


def test_truncated_ply_error_names_file_and_property(tmp_path: Path) -> None:
    model = random_model(10, 1, seed=2)
    data = ply_bytes(model)
    header_len = data.index(b"end_header\n") + 11
    stride = 4 * len(ply_property_names(1))
    cut = header_len + 7 * stride + 4 * 9 + 2  # inside vertex 7, property index 9 (f_rest_0)
    path = tmp_path / "trunc.ply"
    path.write_bytes(data[:cut])
    with pytest.raises(PlyFormatError) as exc:
        read_ply(path)
    msg = str(exc.value)
    assert str(path) in msg and "truncated" in msg and "'f_rest_0'" in msg and "vertex 7" in msg


def test_missing_property_error(tmp_path: Path) -> None:
    model = random_model(4, 0, seed=1)
    data = ply_bytes(model).replace(b"property float scale_1\n", b"property float scale_X\n")
    path = tmp_path / "missing.ply"
    path.write_bytes(data)
    with pytest.raises(PlyFormatError, match=r"missing.ply: missing required vertex property 'scale_1'"):
        read_ply(path)


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        (b"not a ply at all", "not a PLY"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
            "unsupported PLY format",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float16 x\nend_header\n",
            "unknown property type",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement face 0\nproperty list uchar int vertex_indices\n"
            b"element vertex 0\nend_header\n",
            "list property",
        ),
        (b"ply\nformat binary_little_endian 1.0\nelement face 0\nend_header\n", "no 'vertex' element"),
    ],
)
def test_malformed_headers(tmp_path: Path, content: bytes, pattern: str) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(PlyFormatError, match=pattern) as exc:
        read_ply(path)
    assert str(path) in str(exc.value)


def test_wrong_f_rest_count_is_rejected(tmp_path: Path) -> None:
    names = ["x", "y", "z"] + [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(6)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 2\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    path = tmp_path / "rest.ply"
    path.write_bytes(header.encode() + np.zeros((2, len(names)), "<f4").tobytes())
    with pytest.raises(PlyFormatError, match="6 f_rest_"):
        read_ply(path)


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(PlyFormatError, match="cannot read PLY"):
        read_ply(tmp_path / "nope.ply")


@pytest.mark.parametrize("sh_degree", [0, 3])
def test_compact_round_trip_within_stated_bound(tmp_path: Path, sh_degree: int) -> None:
    model = random_model(300, sh_degree, seed=20 + sh_degree)
    path = tmp_path / "m.gsc"
    n = write_compact(model, path)
    back = read_compact(path)
    assert n == path.stat().st_size
    assert torch.equal(back.means, model.means)

    def f16_ok(a: torch.Tensor, b: torch.Tensor) -> bool:
        bound = torch.maximum(a.abs() * 2.0**-11, torch.full_like(a, 2.0**-24))
        return bool(((a - b).abs() <= bound).all())

    assert f16_ok(model.log_scales, back.log_scales)
    assert f16_ok(model.opacity_logits, back.opacity_logits)
    assert f16_ok(model.sh0, back.sh0)
    q = model.quats / model.quats.norm(dim=-1, keepdim=True)
    assert f16_ok(q, back.quats)
    if sh_degree:
        flat = model.shN.reshape(300, -1)
        step = (flat.max(dim=0).values - flat.min(dim=0).values) / 255.0
        err = (back.shN.reshape(300, -1) - flat).abs()
        assert bool((err <= step / 2 + 1e-6).all())
        assert float(err.max()) > 0  # lossy, not a copy
    # Deterministic: encoding the same tensors again gives the same bytes.
    assert compact_bytes(model.clone()) == path.read_bytes()
    rep = storage_report(model)
    assert rep.ply_bytes == len(ply_bytes(model))
    assert rep.compact_bytes == n
    assert rep.compression_ratio > 1.5
    assert rep.ply_bytes_per_gaussian == 4 * (17 + 3 * (num_sh_bases(sh_degree) - 1))


def test_compact_rejects_corruption(tmp_path: Path) -> None:
    data = compact_bytes(random_model(10, 1, seed=0))
    with pytest.raises(PlyFormatError, match="bad magic"):
        decode_compact(b"XXXX" + data[4:], "x.gsc")
    with pytest.raises(PlyFormatError, match="corrupt or truncated"):
        decode_compact(data[:-5], "x.gsc")


def test_init_from_points_and_ply(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (50, 3))
    rgb = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    m = init_from_points(xyz, rgb, sh_degree=2, init_opacity=0.1, seed=4)
    assert m.num_gaussians == 50 and m.sh_degree == 2
    assert torch.allclose(m.sh0[:, 0] * SH_C0 + 0.5, torch.from_numpy(rgb / 255.0).float(), atol=1e-6)
    assert torch.allclose(torch.sigmoid(m.opacity_logits), torch.full((50,), 0.1), atol=1e-6)
    assert torch.allclose(m.quats.norm(dim=-1), torch.ones(50), atol=1e-6)
    # Isotropic scale = mean distance to the 3 nearest neighbours.
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=-1)
    d.sort(axis=1)
    assert np.allclose(np.exp(m.log_scales[:, 0].numpy()), d[:, 1:4].mean(axis=1), rtol=1e-5)
    again = init_from_points(xyz, rgb, sh_degree=2, init_opacity=0.1, seed=4)
    assert torch.equal(m.quats, again.quats)
    sub = init_from_points(xyz, rgb, sh_degree=0, max_points=20, seed=1)
    assert sub.num_gaussians == 20
    write_ply(m, tmp_path / "i.ply")
    assert_models_equal(m, read_ply(tmp_path / "i.ply"))
    with pytest.raises(GaussianModelError, match="init rgb"):
        init_from_points(xyz, rgb[:10], sh_degree=0)
    with pytest.raises(GaussianModelError, match="shN"):
        GaussianModel(m.means, m.log_scales, m.quats, m.opacity_logits, m.sh0, torch.zeros(50, 2, 3))
