"""Standard 3DGS PLY checkpoints (graphdeco-inria / nerfstudio Splatfacto layout) and a compact encoding.

PLY layout written by :func:`write_ply` (as graphdeco ``save_ply`` / nerfstudio ``ExportGaussianSplat``)::

    ply
    format binary_little_endian 1.0
    comment Vertical Axis: z
    element vertex N
    property float x, y, z, nx, ny, nz            (normals are zeros)
    property float f_dc_0 .. f_dc_2               (DC SH per channel)
    property float f_rest_0 .. f_rest_{3(K-1)-1}  (channel-major: R coeffs 1..K-1, then G, then B)
    property float opacity                        (logit)
    property float scale_0 .. scale_2             (log)
    property float rot_0 .. rot_3                 (w, x, y, z)
    end_header
    <N records of float32, little endian>

:func:`read_ply` imports any PLY of this family: any SH degree, any extra scalar properties (ignored), other
elements after ``vertex`` (ignored), binary little or big endian, any scalar numeric property types (converted
to float32), Splatfacto's ``ply_color_mode="rgb"`` variant (uchar ``red/green/blue`` instead of ``f_dc_*``).

Compact encoding (``.gsc``, this project's own format, :func:`write_compact` / :func:`read_compact`)::

    magic  b"GSC1"                        4 bytes
    header uint32 little endian x 4       version (1), N, sh_degree, flags (0)
    body   zlib (level 9) of the concatenation of
        means          float32 (N, 3)
        log_scales     float16 (N, 3)
        quats          float16 (N, 4)     (w, x, y, z), normalised before encoding
        opacity_logits float16 (N,)       clamped to [-30, 30]
        sh0            float16 (N, 3)
        shN_lo         float32 (3 (K-1),) per-column minimum   (column = coefficient x channel, gsplat order)
        shN_step       float32 (3 (K-1),) per-column step = (max - min) / 255
        shN_q          uint8   (N, 3 (K-1)) round((shN - lo) / step)

Error bound (tested): means exact; log-scales, quaternion components, opacity logits and sh0 within float16
round-to-nearest, i.e. ``|err| <= 2^-11 |x|`` for ``|x| >= 2^-14`` and ``<= 2^-25`` below; quaternions are
stored normalised (the rotation is what is preserved); shN within ``step / 2`` of its column (plus float32
rounding). Size at degree 3: 34 + 45 = 79 bytes per Gaussian before zlib, vs 248 in the PLY.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.errors import InputError
from pipeline.splat.model import SH_C0, GaussianModel, num_sh_bases, sh_degree_from_bases


class PlyFormatError(InputError):
    """A PLY or compact splat file is malformed, truncated or lacks a required property (message names it)."""


_PLY_TYPES: dict[str, str] = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}

_MAX_HEADER_BYTES = 1 << 20


def ply_property_names(sh_degree: int) -> list[str]:
    """Vertex property names in write order for a given SH degree.

    Args:
        sh_degree: SH degree 0..4.

    Returns:
        ``['x', 'y', 'z', 'nx', 'ny', 'nz', 'f_dc_0', ..., 'rot_3']`` (17 + 3 ((d+1)^2 - 1) names).
    """
    n_rest = 3 * (num_sh_bases(sh_degree) - 1)
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(n_rest)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )


def _model_to_records(model: GaussianModel) -> np.ndarray:
    """(N, P) float32 matrix of the PLY properties in write order."""
    n = model.num_gaussians
    k1 = model.shN.shape[1]
    # gsplat order (N, K-1, 3) -> graphdeco channel-major (N, 3, K-1) -> flat.
    f_rest = model.shN.detach().cpu().transpose(1, 2).reshape(n, 3 * k1)
    cols = [
        model.means.detach().cpu(),
        torch.zeros(n, 3, dtype=torch.float32),
        model.sh0.detach().cpu().reshape(n, 3),
        f_rest,
        model.opacity_logits.detach().cpu().reshape(n, 1),
        model.log_scales.detach().cpu(),
        model.quats.detach().cpu(),
    ]
    return np.ascontiguousarray(torch.cat(cols, dim=1).numpy().astype("<f4", copy=False))


def ply_bytes(model: GaussianModel) -> bytes:
    """Serialise a model to the standard PLY layout (deterministic: same tensors, same bytes).

    Args:
        model: the splat.

    Returns:
        The complete file content.
    """
    names = ply_property_names(model.sh_degree)
    header = ["ply", "format binary_little_endian 1.0", "comment Vertical Axis: z"]
    header.append(f"element vertex {model.num_gaussians}")
    header += [f"property float {name}" for name in names]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + _model_to_records(model).tobytes()


def _write_atomic(path: Path, data: bytes) -> int:
    """Write ``data`` to ``path`` through a temporary file and a rename; returns the byte count."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return len(data)


def write_ply(model: GaussianModel, path: str | Path) -> int:
    """Write a model as a standard 3DGS PLY (atomically: temp file + rename).

    Args:
        model: the splat.
        path: destination file.

    Returns:
        Number of bytes written.
    """
    return _write_atomic(Path(path), ply_bytes(model))


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    props: tuple[tuple[str, str], ...]  # (name, numpy dtype code) for scalars
    list_props: tuple[str, ...]


def _parse_header(data: bytes, src: str) -> tuple[str, list[_Element], int]:
    end = data.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if not data.startswith(b"ply") or end < 0:
        raise PlyFormatError(f"{src}: not a PLY file (missing 'ply' magic or 'end_header')")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise PlyFormatError(f"{src}: header ends without a newline after 'end_header'")
    try:
        lines = data[:end].decode("ascii").replace("\r", "").split("\n")
    except UnicodeDecodeError as exc:
        raise PlyFormatError(f"{src}: PLY header is not ASCII") from exc
    fmt = ""
    elements: list[_Element] = []
    cur: dict[str, object] | None = None

    def close() -> None:
        if cur is not None:
            elements.append(
                _Element(
                    str(cur["name"]),
                    int(cur["count"]),  # type: ignore[call-overload]
                    tuple(cur["props"]),  # type: ignore[arg-type]
                    tuple(cur["lists"]),  # type: ignore[arg-type]
                )
            )

    for lineno, raw in enumerate(lines[1:], start=2):
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2:
                raise PlyFormatError(f"{src}: header line {lineno}: malformed 'format' line")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise PlyFormatError(f"{src}: header line {lineno}: malformed element line {raw!r}")
            close()
            cur = {"name": tok[1], "count": int(tok[2]), "props": [], "lists": []}
        elif tok[0] == "property":
            if cur is None:
                raise PlyFormatError(f"{src}: header line {lineno}: property before any element")
            if len(tok) >= 2 and tok[1] == "list":
                if len(tok) != 5:
                    raise PlyFormatError(f"{src}: header line {lineno}: malformed list property {raw!r}")
                cur["lists"].append(tok[4])  # type: ignore[attr-defined]
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                cur["props"].append((tok[2], _PLY_TYPES[tok[1]]))  # type: ignore[attr-defined]
            else:
                raise PlyFormatError(f"{src}: header line {lineno}: unknown property type in {raw!r}")
        else:
            raise PlyFormatError(f"{src}: header line {lineno}: unexpected keyword {tok[0]!r}")
    close()
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise PlyFormatError(
            f"{src}: unsupported PLY format {fmt or '(none)'!r} (binary little/big endian only)"
        )
    return fmt, elements, nl + 1


def parse_ply_vertices(data: bytes, src: str = "<bytes>") -> np.ndarray:
    """Parse the ``vertex`` element of a binary PLY into a numpy structured array.

    Args:
        data: whole file content.
        src: name used in error messages (the file path).

    Returns:
        Structured array of shape (N,) with one field per scalar vertex property (file's dtypes).

    Raises:
        PlyFormatError: malformed header, no vertex element, list properties in or before the vertex element,
            or a body shorter than the header declares (names the property where the data stops).
    """
    fmt, elements, body = _parse_header(data, src)
    endian = "<" if fmt == "binary_little_endian" else ">"
    offset = body
    for el in elements:
        if el.list_props:
            raise PlyFormatError(
                f"{src}: element {el.name!r} has list property {el.list_props[0]!r}; only scalar properties "
                "are supported before/in the vertex element"
            )
        dtype = np.dtype([(name, endian + code) for name, code in el.props])
        if len(set(n for n, _ in el.props)) != len(el.props):
            raise PlyFormatError(f"{src}: element {el.name!r} has duplicate property names")
        nbytes = dtype.itemsize * el.count
        if el.name == "vertex":
            avail = len(data) - offset
            if avail < nbytes:
                row, within = divmod(avail, dtype.itemsize) if dtype.itemsize else (0, 0)
                fields: dict[str, Any] = dict(dtype.fields or {})
                prop = next((nm for nm in fields if fields[nm][1] + dtype[nm].itemsize > within), "?")
                raise PlyFormatError(
                    f"{src}: truncated PLY: vertex data is {avail} bytes, header declares {el.count} x "
                    f"{dtype.itemsize} = {nbytes}; data ends in vertex {row} at property {prop!r}"
                )
            return np.frombuffer(data, dtype=dtype, count=el.count, offset=offset)
        offset += nbytes
    raise PlyFormatError(f"{src}: no 'vertex' element in PLY header")


def _column(v: np.ndarray, name: str, src: str) -> np.ndarray:
    if v.dtype.names is None or name not in v.dtype.names:
        raise PlyFormatError(f"{src}: missing required vertex property {name!r}")
    return np.asarray(v[name], dtype=np.float32)


def model_from_vertices(v: np.ndarray, src: str = "<bytes>") -> GaussianModel:
    """Convert parsed PLY vertices (see :func:`parse_ply_vertices`) to a model.

    Args:
        v: (N,) structured array.
        src: name used in error messages.

    Returns:
        The model (float32, SH degree from the number of ``f_rest_*`` properties).

    Raises:
        PlyFormatError: a required property is missing, or the ``f_rest_*`` count is not 3 ((d+1)^2 - 1).
    """
    names = set(v.dtype.names or ())
    n = v.shape[0]
    n_rest = 0
    while f"f_rest_{n_rest}" in names:
        n_rest += 1
    extra_rest = [p for p in names if p.startswith("f_rest_") and p[7:].isdigit() and int(p[7:]) >= n_rest]
    if extra_rest:
        raise PlyFormatError(
            f"{src}: f_rest properties are not contiguous from f_rest_0 (missing f_rest_{n_rest})"
        )
    if n_rest % 3:
        raise PlyFormatError(f"{src}: number of f_rest_* properties ({n_rest}) is not a multiple of 3")
    try:
        sh_degree = sh_degree_from_bases(n_rest // 3 + 1)
    except ValueError as exc:
        raise PlyFormatError(f"{src}: {n_rest} f_rest_* properties do not match any SH degree 0..4") from exc
    k1 = num_sh_bases(sh_degree) - 1

    def stack(cols: list[str]) -> torch.Tensor:
        if not cols:
            return torch.zeros(n, 0, dtype=torch.float32)
        return torch.from_numpy(np.stack([_column(v, c, src) for c in cols], axis=1).reshape(n, len(cols)))

    if "f_dc_0" in names or not {"red", "green", "blue"} <= names:
        sh0 = stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    else:  # Splatfacto ply_color_mode="rgb": uchar colours instead of DC coefficients.
        rgb = stack(["red", "green", "blue"])
        scale = 255.0 if v.dtype["red"].kind in "ui" else 1.0
        sh0 = ((rgb / scale - 0.5) / SH_C0).to(torch.float32)
    shN = stack([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, k1).transpose(1, 2).contiguous()
    return GaussianModel(
        means=stack(["x", "y", "z"]),
        log_scales=stack(["scale_0", "scale_1", "scale_2"]),
        quats=stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
        opacity_logits=stack(["opacity"]).reshape(n).contiguous(),
        sh0=sh0.reshape(n, 1, 3).contiguous(),
        shN=shN,
    )


def read_ply(path: str | Path) -> GaussianModel:
    """Read a standard 3DGS PLY (ours, graphdeco or Splatfacto export).

    Args:
        path: PLY file.

    Returns:
        The model; for files written by :func:`write_ply` the tensors are bit-identical to what was written.

    Raises:
        PlyFormatError: unreadable, malformed or truncated file, or a missing required property
            (the message names the file and the property).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PlyFormatError(f"{path}: cannot read PLY: {exc}") from exc
    return model_from_vertices(parse_ply_vertices(data, str(path)), str(path))


# ------------------------------------------------------------------------------------------ compact format

_GSC_MAGIC = b"GSC1"
_GSC_VERSION = 1


def compact_bytes(model: GaussianModel) -> bytes:
    """Encode a model in the compact ``.gsc`` format (see module docstring; deterministic).

    Args:
        model: the splat.

    Returns:
        File content.
    """
    n, d = model.num_gaussians, model.sh_degree
    k1 = model.shN.shape[1]
    q = model.quats.detach().cpu()
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    shn = model.shN.detach().cpu().reshape(n, 3 * k1).numpy().astype(np.float32)
    if n and k1:
        lo = shn.min(axis=0)
        step = ((shn.max(axis=0) - lo) / 255.0).astype(np.float32)
        safe = np.where(step > 0, step, 1.0).astype(np.float32)
        codes = np.clip(np.rint((shn - lo) / safe), 0, 255).astype(np.uint8)
    else:
        lo = np.zeros(3 * k1, np.float32)
        step = np.zeros(3 * k1, np.float32)
        codes = np.zeros((n, 3 * k1), np.uint8)
    parts = [
        model.means.detach().cpu().numpy().astype("<f4"),
        model.log_scales.detach().cpu().numpy().astype("<f2"),
        q.numpy().astype("<f2"),
        np.clip(model.opacity_logits.detach().cpu().numpy(), -30.0, 30.0).astype("<f2"),
        model.sh0.detach().cpu().numpy().reshape(n, 3).astype("<f2"),
        lo.astype("<f4"),
        step.astype("<f4"),
        codes,
    ]
    body = zlib.compress(b"".join(np.ascontiguousarray(p).tobytes() for p in parts), 9)
    return _GSC_MAGIC + struct.pack("<4I", _GSC_VERSION, n, d, 0) + body


def write_compact(model: GaussianModel, path: str | Path) -> int:
    """Write a model in the compact ``.gsc`` format (atomically).

    Args:
        model: the splat.
        path: destination file.

    Returns:
        Number of bytes written.
    """
    return _write_atomic(Path(path), compact_bytes(model))


def decode_compact(data: bytes, src: str = "<bytes>") -> GaussianModel:
    """Decode compact ``.gsc`` bytes.

    Args:
        data: file content.
        src: name used in error messages.

    Returns:
        The (lossy, see module docstring for the bound) model.

    Raises:
        PlyFormatError: bad magic/version, corrupt or truncated body.
    """
    if len(data) < 20 or data[:4] != _GSC_MAGIC:
        raise PlyFormatError(f"{src}: not a compact splat file (bad magic)")
    version, n, d, _flags = struct.unpack("<4I", data[4:20])
    if version != _GSC_VERSION:
        raise PlyFormatError(f"{src}: unsupported compact splat version {version}")
    try:
        k1 = num_sh_bases(d) - 1
    except ValueError as exc:
        raise PlyFormatError(f"{src}: bad sh_degree {d} in compact header") from exc
    try:
        body = zlib.decompress(data[20:])
    except zlib.error as exc:
        raise PlyFormatError(f"{src}: corrupt or truncated compact body: {exc}") from exc
    layout = [
        ("means", "<f4", (n, 3)),
        ("log_scales", "<f2", (n, 3)),
        ("quats", "<f2", (n, 4)),
        ("opacity_logits", "<f2", (n,)),
        ("sh0", "<f2", (n, 3)),
        ("shN_lo", "<f4", (3 * k1,)),
        ("shN_step", "<f4", (3 * k1,)),
        ("shN_q", "u1", (n, 3 * k1)),
    ]
    need = sum(np.dtype(t).itemsize * int(np.prod(s)) for _, t, s in layout)
    if len(body) != need:
        raise PlyFormatError(
            f"{src}: compact body is {len(body)} bytes, expected {need} for N={n}, degree {d}"
        )
    arrays: dict[str, np.ndarray] = {}
    off = 0
    for name, t, shape in layout:
        cnt = int(np.prod(shape))
        arrays[name] = np.frombuffer(body, dtype=t, count=cnt, offset=off).reshape(shape)
        off += np.dtype(t).itemsize * cnt
    shn = arrays["shN_lo"][None, :] + arrays["shN_q"].astype(np.float32) * arrays["shN_step"][None, :]

    def f32(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.array(a, dtype=np.float32, copy=True))

    return GaussianModel(
        means=f32(arrays["means"]),
        log_scales=f32(arrays["log_scales"]),
        quats=f32(arrays["quats"]),
        opacity_logits=f32(arrays["opacity_logits"]),
        sh0=f32(arrays["sh0"]).reshape(n, 1, 3),
        shN=f32(shn).reshape(n, k1, 3),
    )


def read_compact(path: str | Path) -> GaussianModel:
    """Read a compact ``.gsc`` file.

    Args:
        path: file.

    Returns:
        The decoded model.

    Raises:
        PlyFormatError: unreadable or malformed file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PlyFormatError(f"{path}: cannot read compact splat: {exc}") from exc
    return decode_compact(data, str(path))


# ------------------------------------------------------------------------------------------ storage report


@dataclass(frozen=True)
class StorageReport:
    """Storage of a splat (for the paper's Table II).

    Attributes:
        n_gaussians: number of Gaussians.
        sh_degree: SH degree.
        ply_bytes: size of the standard PLY.
        ply_bytes_per_gaussian: PLY record size (4 x (17 + 3 ((d+1)^2 - 1))).
        compact_bytes: size of the compact ``.gsc`` encoding.
        compression_ratio: ``ply_bytes / compact_bytes``.
    """

    n_gaussians: int
    sh_degree: int
    ply_bytes: int
    ply_bytes_per_gaussian: int
    compact_bytes: int
    compression_ratio: float

    @property
    def ply_mb(self) -> float:
        """PLY size in MB (10^6 bytes)."""
        return self.ply_bytes / 1e6


def storage_report(model: GaussianModel) -> StorageReport:
    """Measure the PLY and compact sizes of a model (encodes both in memory).

    Args:
        model: the splat.

    Returns:
        A :class:`StorageReport`.
    """
    ply = len(ply_bytes(model))
    compact = len(compact_bytes(model))
    return StorageReport(
        n_gaussians=model.num_gaussians,
        sh_degree=model.sh_degree,
        ply_bytes=ply,
        ply_bytes_per_gaussian=4 * len(ply_property_names(model.sh_degree)),
        compact_bytes=compact,
        compression_ratio=ply / compact if compact else float("inf"),
    )
