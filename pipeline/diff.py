"""Dataset diff of two MCAP artefacts, built on polars.

Compares, per topic: schema name and fingerprint (:func:`schema_fingerprint`), message counts, and message
contents by index in log-time order: numeric fields with ``|b - a| <= atol + rtol * |a|``, strings/bools/enums
exactly, poses as metres and degrees, images by PSNR (identical bytes short-circuit), depth and point clouds
numerically, other bytes by hash. Also metadata records (reported) and sidecar hashes (a difference counts).
See :func:`diff_files`.
"""

from __future__ import annotations

import hashlib
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

from pipeline.errors import InputError
from pipeline.io.mcap_io import McapReader

_NUMERIC = {
    FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT, FieldDescriptor.TYPE_INT32, FieldDescriptor.TYPE_INT64,
    FieldDescriptor.TYPE_UINT32, FieldDescriptor.TYPE_UINT64, FieldDescriptor.TYPE_SINT32,
    FieldDescriptor.TYPE_SINT64, FieldDescriptor.TYPE_FIXED32, FieldDescriptor.TYPE_FIXED64,
    FieldDescriptor.TYPE_SFIXED32, FieldDescriptor.TYPE_SFIXED64,
}


@dataclass(frozen=True)
class Tolerance:
    """How different two values may be and still count as the same."""

    atol: float = 1e-6
    rtol: float = 1e-5
    pose_m: float = 1e-3
    pose_deg: float = 0.1
    psnr_db: float = 40.0


@dataclass
class _Checks:
    """Per-message comparison results accumulated for one topic."""

    numeric: list[tuple[int, str, float, float]] = field(default_factory=list)
    exact: list[tuple[int, str, str, str]] = field(default_factory=list)
    special: list[tuple[int, str, float, bool]] = field(default_factory=list)  # (idx, check, value, ok)


def _quat_angle_deg(qa: tuple[float, ...], qb: tuple[float, ...]) -> float:
    a = np.asarray(qa, dtype=np.float64)
    b = np.asarray(qb, dtype=np.float64)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 0.0 if na == nb else 180.0
    d = abs(float(np.dot(a / na, b / nb)))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return -math.inf
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def _decode_compressed(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


def _compare(a: Message, b: Message, idx: int, prefix: str, out: _Checks, tol: Tolerance) -> None:
    """Walk two messages of the same type and record leaf comparisons."""
    desc = a.DESCRIPTOR
    name = desc.full_name
    # Pose-like messages: translation in metres, rotation in degrees (q and -q are the same rotation).
    pos_f, rot_f = None, None
    if name == "foxglove.Pose":
        pos_f, rot_f = "position", "orientation"
    elif name == "foxglove.FrameTransform":
        pos_f, rot_f = "translation", "rotation"
    if pos_f and rot_f:
        pa, pb = getattr(a, pos_f), getattr(b, pos_f)
        dist = math.dist((pa.x, pa.y, pa.z), (pb.x, pb.y, pb.z))
        qa, qb = getattr(a, rot_f), getattr(b, rot_f)
        ang = _quat_angle_deg((qa.x, qa.y, qa.z, qa.w), (qb.x, qb.y, qb.z, qb.w))
        out.special.append((idx, f"{prefix}pose_m", dist, dist <= tol.pose_m))
        out.special.append((idx, f"{prefix}pose_deg", ang, ang <= tol.pose_deg))
    if name == "gsplatvnm.Pose2D":
        dist = math.hypot(a.x - b.x, a.y - b.y)  # type: ignore[attr-defined]
        ang = abs(math.degrees((b.yaw - a.yaw + math.pi) % (2 * math.pi) - math.pi))  # type: ignore[attr-defined]
        out.special.append((idx, f"{prefix}pose_m", dist, dist <= tol.pose_m))
        out.special.append((idx, f"{prefix}pose_deg", ang, ang <= tol.pose_deg))
        return
    for f in desc.fields:
        path = prefix + f.name
        if pos_f and f.name in (pos_f, rot_f):
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if f.type == FieldDescriptor.TYPE_MESSAGE:
            if f.message_type.GetOptions().map_entry:
                keys = sorted(set(va) | set(vb))
                for k in keys:
                    x, y = va.get(k), vb.get(k)
                    if isinstance(x, (int, float)) and isinstance(y, (int, float)):
                        out.numeric.append((idx, f"{path}[{k}]", float(x), float(y)))
                    else:
                        out.exact.append((idx, f"{path}[{k}]", repr(x), repr(y)))
            elif f.is_repeated:
                if len(va) != len(vb):
                    out.exact.append((idx, f"{path}.len", str(len(va)), str(len(vb))))
                for i, (x, y) in enumerate(zip(va, vb, strict=False)):
                    _compare(x, y, idx, f"{path}[{i}].", out, tol)
            elif a.HasField(f.name) or b.HasField(f.name):
                _compare(va, vb, idx, path + ".", out, tol)
        elif f.type == FieldDescriptor.TYPE_BYTES:
            _compare_bytes(a, b, f.name, idx, path, out, tol)
        elif f.type in _NUMERIC:
            if f.is_repeated:
                if len(va) != len(vb):
                    out.exact.append((idx, f"{path}.len", str(len(va)), str(len(vb))))
                out.numeric.extend((idx, f"{path}[{i}]", float(x), float(y)) for i, (x, y) in
                                   enumerate(zip(va, vb, strict=False)))
            else:
                out.numeric.append((idx, path, float(va), float(vb)))
        else:
            out.exact.append((idx, path, str(list(va) if f.is_repeated else va),
                              str(list(vb) if f.is_repeated else vb)))


def _compare_bytes(a: Message, b: Message, fname: str, idx: int, path: str, out: _Checks, tol: Tolerance) -> None:
    da, db = getattr(a, fname), getattr(b, fname)
    if da == db:
        return
    name = a.DESCRIPTOR.full_name
    if name == "foxglove.CompressedImage":
        try:
            p = _psnr(_decode_compressed(da), _decode_compressed(db))
        except Exception:  # noqa: BLE001 - undecodable image: fall back to "different"
            p = -math.inf
        out.special.append((idx, f"{path}:psnr_db", p, p >= tol.psnr_db))
        return
    if name == "foxglove.RawImage" and a.encoding == b.encoding == "32FC1":  # type: ignore[attr-defined]
        xa, xb = np.frombuffer(da, "<f4"), np.frombuffer(db, "<f4")
        if xa.shape != xb.shape:
            out.special.append((idx, f"{path}:shape", math.inf, False))
            return
        fin = np.isfinite(xa) & np.isfinite(xb)
        mism = int(np.sum(np.isfinite(xa) != np.isfinite(xb)))
        err = np.abs(xa[fin] - xb[fin]) - (tol.atol + tol.rtol * np.abs(xa[fin]))
        worst = float(np.max(np.abs(xa[fin] - xb[fin]))) if fin.any() else 0.0
        out.special.append((idx, f"{path}:max_abs", worst, mism == 0 and bool(np.all(err <= 0))))
        return
    if name == "foxglove.RawImage":
        p = _psnr(np.frombuffer(da, np.uint8), np.frombuffer(db, np.uint8))
        out.special.append((idx, f"{path}:psnr_db", p, p >= tol.psnr_db))
        return
    if name == "foxglove.PointCloud" and a.point_stride == b.point_stride and len(da) == len(db):  # type: ignore
        stride = a.point_stride  # type: ignore[attr-defined]
        floats = [f.offset for f in a.fields if f.type == 7]  # type: ignore[attr-defined]  # FLOAT32
        ra, rb = np.frombuffer(da, np.uint8).reshape(-1, stride), np.frombuffer(db, np.uint8).reshape(-1, stride)
        worst, ok = 0.0, True
        for off in floats:
            xa = ra[:, off:off + 4].copy().view("<f4").ravel()
            xb = rb[:, off:off + 4].copy().view("<f4").ravel()
            d = np.abs(xa - xb)
            worst = max(worst, float(d.max(initial=0.0)))
            ok &= bool(np.all(d <= tol.atol + tol.rtol * np.abs(xa)))
        out.special.append((idx, f"{path}:max_abs", worst, ok))
        return
    out.exact.append((idx, f"{path}:sha256", hashlib.sha256(da).hexdigest()[:16], hashlib.sha256(db).hexdigest()[:16]))


def schema_fingerprint(name: str, encoding: str, data: bytes) -> str:
    """A hash of what a schema says about its own message type.

    For a protobuf schema (a FileDescriptorSet, as MCAP stores it) that is the named message's descriptor and the
    descriptors of every message and enum type its fields use, transitively: adding or editing an unrelated
    message in a shared ``.proto`` file does not change it. Other encodings hash the schema bytes.

    Args:
        name: the schema name (a fully qualified protobuf message name).
        encoding: the schema encoding (``"protobuf"``, ``"jsonschema"``, ...).
        data: the schema bytes.

    Returns:
        Hex sha256.
    """
    if encoding == "protobuf":
        from google.protobuf import descriptor_pb2, descriptor_pool

        try:
            fds = descriptor_pb2.FileDescriptorSet.FromString(data)
            pool = descriptor_pool.DescriptorPool()
            for f in fds.file:
                pool.Add(f)
            root = pool.FindMessageTypeByName(name)
        except Exception:  # not a descriptor set we can read: fall back to the bytes
            return hashlib.sha256(data).hexdigest()
        parts: dict[str, bytes] = {}
        todo: list[Any] = [root]
        while todo:
            d = todo.pop()
            if d.full_name in parts:
                continue
            if hasattr(d, "fields"):
                proto: Any = descriptor_pb2.DescriptorProto()
                todo.extend(f.message_type for f in d.fields if f.message_type is not None)
                todo.extend(f.enum_type for f in d.fields if f.enum_type is not None)
            else:
                proto = descriptor_pb2.EnumDescriptorProto()
            d.CopyToProto(proto)
            parts[d.full_name] = proto.SerializeToString(deterministic=True)
        h = hashlib.sha256()
        for full_name in sorted(parts):
            h.update(full_name.encode() + b"\0" + parts[full_name] + b"\n")
        return h.hexdigest()
    return hashlib.sha256(data).hexdigest()


def _schemas(reader: McapReader) -> dict[str, tuple[str, str, str, int]]:
    """``{topic: (schema name, schema fingerprint, message encoding, count)}``."""
    summary = reader.summary
    out = {}
    stats = summary.statistics
    for cid, ch in summary.channels.items():
        s = summary.schemas.get(ch.schema_id)
        n = int(stats.channel_message_counts.get(cid, 0)) if stats else 0
        out[ch.topic] = (s.name if s else "", schema_fingerprint(s.name, s.encoding, s.data) if s else "",
                         ch.message_encoding, n)
    return out


@dataclass
class DiffReport:
    a: Path
    b: Path
    topics: pl.DataFrame
    metadata: pl.DataFrame
    sidecars: pl.DataFrame
    worst: pl.DataFrame

    @property
    def ok(self) -> bool:
        return bool((self.topics["status"] == "same").all()) and bool((self.sidecars["status"] == "same").all())

    def to_markdown(self) -> str:
        lines = [f"### Dataset diff: `{self.a.name}` vs `{self.b.name}`", "",
                 f"**{'no differences beyond tolerance' if self.ok else 'DIFFERENT'}**", ""]
        lines += ["| topic | status | schema | messages a → b | compared | violations | worst |",
                  "|---|---|---|---|---|---|---|"]
        for r in self.topics.iter_rows(named=True):
            schema = r["schema_a"] if r["schema_a"] == r["schema_b"] else f"{r['schema_a']} → {r['schema_b']}"
            lines.append(f"| `{r['topic']}` | {r['status']} | {schema} | {r['count_a']} → {r['count_b']} | "
                         f"{r['compared']} | {r['violations']} | {r['worst']} |")
        if self.sidecars.height:
            lines += ["", "| sidecar | status | sha256 a | sha256 b |", "|---|---|---|---|"]
            for r in self.sidecars.iter_rows(named=True):
                lines.append(f"| {r['name']} | {r['status']} | `{r['sha_a'][:12]}` | `{r['sha_b'][:12]}` |")
        if self.metadata.height:
            lines += ["", "Metadata differences (reported, not failing):", "",
                      "| record | key | a | b |", "|---|---|---|---|"]
            for r in self.metadata.iter_rows(named=True):
                lines.append(f"| {r['record']} | {r['key']} | {r['a'][:60]} | {r['b'][:60]} |")
        return "\n".join(lines) + "\n"


def _worst_text(df: pl.DataFrame) -> str:
    if df.height == 0:
        return ""
    r = df.sort("excess", descending=True).row(0, named=True)
    return f"{r['field']}[#{r['idx']}]: {r['value']:.4g}"


def diff_files(a: Path, b: Path, tol: Tolerance | None = None, max_messages: int | None = None) -> DiffReport:
    """Compare two MCAP files.

    Args:
        a, b: the files ("a" is the reference, e.g. the golden copy).
        tol: tolerances.
        max_messages: compare at most this many messages per topic (all by default).

    Returns:
        A report whose ``ok`` is False when anything differs beyond tolerance.

    Raises:
        InputError: a file is not a readable MCAP.
    """
    tol = tol or Tolerance()
    ra = McapReader(a)
    try:
        rb = McapReader(b)
    except InputError:
        ra.close()
        raise
    try:  # a sidecar is compared by its recorded digest: a file that is there must match it
        ra.verify_sidecars(missing_ok=True)
        rb.verify_sidecars(missing_ok=True)
    except InputError:
        ra.close()
        rb.close()
        raise
    sa, sb = _schemas(ra), _schemas(rb)
    rows = []
    worst_frames = []
    try:
        for topic in sorted(set(sa) | set(sb)):
            ta, tb = sa.get(topic), sb.get(topic)
            row: dict[str, Any] = {
                "topic": topic, "schema_a": ta[0] if ta else "", "schema_b": tb[0] if tb else "",
                "count_a": ta[3] if ta else 0, "count_b": tb[3] if tb else 0, "compared": 0, "violations": 0,
                "worst": "",
            }
            if ta is None or tb is None:
                row["status"] = "added" if ta is None else "removed"
            elif ta[0] != tb[0] or ta[1] != tb[1]:
                row["status"] = "schema_changed"
            else:
                checks = _Checks()
                n = 0
                for (_, ma), (_, mb) in zip(ra.messages(topic), rb.messages(topic), strict=False):
                    _compare(ma, mb, n, "", checks, tol)
                    n += 1
                    if max_messages is not None and n >= max_messages:
                        break
                row["compared"] = n
                viol, worst = _violations(checks, tol)
                row["violations"] = viol.height
                row["worst"] = _worst_text(viol if viol.height else worst)
                if viol.height:
                    worst_frames.append(viol.with_columns(pl.lit(topic).alias("topic")))
                if ta[3] != tb[3]:
                    row["status"] = "count_changed"
                elif viol.height:
                    row["status"] = "changed"
                else:
                    row["status"] = "same"
            rows.append(row)
        meta = _metadata_diff(ra.metadata(), rb.metadata())
        side = _sidecar_diff(ra.sidecars(), rb.sidecars())
    finally:
        ra.close()
        rb.close()
    topics = pl.DataFrame(rows, schema={"topic": pl.Utf8, "status": pl.Utf8, "schema_a": pl.Utf8,
                                        "schema_b": pl.Utf8, "count_a": pl.Int64, "count_b": pl.Int64,
                                        "compared": pl.Int64, "violations": pl.Int64, "worst": pl.Utf8})
    topics = topics.select(["topic", "status", "schema_a", "schema_b", "count_a", "count_b", "compared",
                            "violations", "worst"])
    worst_all = pl.concat(worst_frames) if worst_frames else pl.DataFrame(
        schema={"idx": pl.Int64, "field": pl.Utf8, "value": pl.Float64, "excess": pl.Float64, "topic": pl.Utf8})
    return DiffReport(a=a, b=b, topics=topics, metadata=meta, sidecars=side, worst=worst_all)


def _violations(c: _Checks, tol: Tolerance) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(violations, all numeric deltas) as frames with columns idx, field, value, excess."""
    frames = []
    if c.numeric:
        num = pl.DataFrame(c.numeric, schema={"idx": pl.Int64, "field": pl.Utf8, "a": pl.Float64, "b": pl.Float64},
                           orient="row")
        num = num.with_columns((pl.col("b") - pl.col("a")).abs().fill_nan(0.0).alias("value"))
        both_nan = pl.col("a").is_nan() & pl.col("b").is_nan()
        same_inf = (pl.col("a") == pl.col("b"))
        limit = tol.atol + tol.rtol * pl.col("a").abs()
        num = num.with_columns(
            pl.when(both_nan | same_inf).then(0.0).otherwise(pl.col("value") - limit).alias("excess"))
        frames.append(num.select(["idx", "field", "value", "excess"]))
    if c.exact:
        ex = pl.DataFrame(c.exact, schema={"idx": pl.Int64, "field": pl.Utf8, "a": pl.Utf8, "b": pl.Utf8},
                          orient="row")
        ex = ex.with_columns(pl.lit(1.0).alias("value"),
                             pl.when(pl.col("a") == pl.col("b")).then(-1.0).otherwise(1.0).alias("excess"))
        frames.append(ex.select(["idx", "field", "value", "excess"]))
    if c.special:
        sp = pl.DataFrame(c.special, schema={"idx": pl.Int64, "field": pl.Utf8, "value": pl.Float64, "ok": pl.Boolean},
                          orient="row")
        sp = sp.with_columns(pl.when(pl.col("ok")).then(-1.0).otherwise(1.0).alias("excess"))
        frames.append(sp.select(["idx", "field", "value", "excess"]))
    if not frames:
        empty = pl.DataFrame(schema={"idx": pl.Int64, "field": pl.Utf8, "value": pl.Float64, "excess": pl.Float64})
        return empty, empty
    allf = pl.concat(frames)
    return allf.filter(pl.col("excess") > 0), allf


def _metadata_diff(ma: dict[str, dict[str, str]], mb: dict[str, dict[str, str]]) -> pl.DataFrame:
    rows = []
    for rec in sorted(set(ma) | set(mb)):
        if rec.startswith("sidecar."):
            continue
        da, db = ma.get(rec, {}), mb.get(rec, {})
        for k in sorted(set(da) | set(db)):
            if da.get(k) != db.get(k):
                rows.append({"record": rec, "key": k, "a": str(da.get(k, "<absent>")), "b": str(db.get(k, "<absent>"))})
    return pl.DataFrame(rows, schema={"record": pl.Utf8, "key": pl.Utf8, "a": pl.Utf8, "b": pl.Utf8})


def _sidecar_diff(sa: dict[str, dict[str, str]], sb: dict[str, dict[str, str]]) -> pl.DataFrame:
    rows = []
    for name in sorted(set(sa) | set(sb)):
        ha, hb = sa.get(name, {}).get("sha256", ""), sb.get(name, {}).get("sha256", "")
        status = "same" if ha == hb else ("added" if not ha else "removed" if not hb else "changed")
        rows.append({"name": name, "status": status, "sha_a": ha, "sha_b": hb})
    return pl.DataFrame(rows, schema={"name": pl.Utf8, "status": pl.Utf8, "sha_a": pl.Utf8, "sha_b": pl.Utf8})
