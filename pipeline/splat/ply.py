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

Both directions go through ``plyfile`` (graphdeco's own PLY library): the writer hands it the records as one
structured array and gets exactly the bytes above; the reader lets it parse the header and memory-map the body.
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

import io
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from plyfile import PlyData, PlyElement, PlyElementParseError, PlyHeaderParseError, PlyListProperty

from pipeline.errors import InputError
from pipeline.splat.model import SH_C0, GaussianModel, num_sh_bases, sh_degree_from_bases


class PlyFormatError(InputError):
    """A PLY or compact splat file is malformed, truncated or lacks a required property (message names it)."""


# A header longer than this is not searched for its end (error messages only).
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
    # (N, P) float32 records viewed as N structured rows: plyfile writes them in one piece after its header.
    vertex = _model_to_records(model).view(np.dtype([(name, "<f4") for name in names])).reshape(-1)
    ply = PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<", comments=["Vertical Axis: z"])
    buf = io.BytesIO()
    ply.write(buf)
    return buf.getvalue()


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


def _header_error(src: str, exc: PlyHeaderParseError) -> str:
    """Our wording of plyfile's header errors (keeps the distinctions callers match on)."""
    msg = str(exc)
    if exc.line == 1 or "early end-of-file" in msg:
        return f"{src}: not a PLY file (missing 'ply' magic or 'end_header'): {msg}"
    if "type" in msg:  # plyfile appends the list of known types: keep the line and the offending type
        return f"{src}: unknown property type in PLY header: {msg.split(' not in [')[0]}"
    return f"{src}: malformed PLY header: {msg}"


def _truncation_error(path: Path, exc: PlyElementParseError) -> str:
    """Name the element, row and, where it can be found, the property at which the data stops.

    plyfile's memory-mapped read reports the row only; for the first element (the vertex element of every 3DGS
    exporter) the property follows from the bytes left after the header.
    """
    el, row = exc.element, exc.row
    name = el.name if el is not None else "?"
    prop = exc.prop.name if exc.prop is not None else None
    declared = ""
    if el is not None:
        dtype = el.dtype()
        declared = f", header declares {el.count} x {dtype.itemsize} = {el.count * dtype.itemsize} bytes"
        if prop is None and dtype.itemsize:
            with path.open("rb") as f:
                head = f.read(_MAX_HEADER_BYTES)
            end = head.find(b"\n", head.find(b"end_header"))
            first = head[: end + 1].split(b"\nelement ", 1)[-1].split(maxsplit=1)[0].decode("ascii", "replace")
            if end >= 0 and first == name:
                within = (path.stat().st_size - end - 1) % dtype.itemsize
                fields: dict[str, Any] = dict(dtype.fields or {})
                prop = next((nm for nm in fields if fields[nm][1] + dtype[nm].itemsize > within), "?")
    at = f" at property {prop!r}" if prop is not None else ""
    return f"{path}: truncated PLY: data ends in {name} {row}{at}{declared} ({exc})"


def read_ply_vertices(path: str | Path) -> np.ndarray:
    """Read the ``vertex`` element of a binary PLY (plyfile, memory-mapped) into a numpy structured array.

    Args:
        path: PLY file.

    Returns:
        Structured array of shape (N,) with one field per scalar vertex property (file's dtypes and byte order).

    Raises:
        PlyFormatError: unreadable file, malformed header, ASCII format, no vertex element, list properties in
            or before the vertex element, or a body shorter than the header declares (names the element, the
            row and the property where the data stops).
    """
    path = Path(path)
    try:
        ply = PlyData.read(str(path))
    except OSError as exc:
        raise PlyFormatError(f"{path}: cannot read PLY: {exc}") from exc
    except PlyHeaderParseError as exc:
        raise PlyFormatError(_header_error(str(path), exc)) from exc
    except PlyElementParseError as exc:
        raise PlyFormatError(_truncation_error(path, exc)) from exc
    except ValueError as exc:  # e.g. two properties with the same name
        raise PlyFormatError(f"{path}: malformed PLY: {exc}") from exc
    if ply.text:
        raise PlyFormatError(f"{path}: unsupported PLY format 'ascii' (binary little/big endian only)")
    for el in ply.elements:
        lists = [prop.name for prop in el.properties if isinstance(prop, PlyListProperty)]
        if lists:
            raise PlyFormatError(
                f"{path}: element {el.name!r} has list property {lists[0]!r}; only scalar properties "
                "are supported before/in the vertex element"
            )
        if el.name == "vertex":
            return np.asarray(el.data)
    raise PlyFormatError(f"{path}: no 'vertex' element in PLY header")


def _column(v: np.ndarray, name: str, src: str) -> np.ndarray:
    if v.dtype.names is None or name not in v.dtype.names:
        raise PlyFormatError(f"{src}: missing required vertex property {name!r}")
    return np.asarray(v[name], dtype=np.float32)


def model_from_vertices(v: np.ndarray, src: str = "<bytes>") -> GaussianModel:
    """Convert PLY vertices (see :func:`read_ply_vertices`) to a model.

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
    return model_from_vertices(read_ply_vertices(path), str(path))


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
