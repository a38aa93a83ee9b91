"""pipeline diff: clean on identical data, and detects pose, topic, schema, image and sidecar changes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.diff import Tolerance, diff_files
from pipeline.geometry import camera_pose
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapWriter, timestamp
from pipeline.io.schemas import pb


def _write(path: Path, *, dx: float = 0.0, yaw_deg: float = 0.0, drop: str | None = None, episode_schema: bool = True,
           noise: float = 0.0, depth_dx: float = 0.0, value: float = 1.0, blob: bytes = b"blob") -> Path:
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (24, 32, 3)).astype(np.uint8)
    side = path.parent / f"{path.stem}.bin"
    side.write_bytes(blob)
    with McapWriter(path, {"stage": "t", "config": {"v": value}}) as w:
        w.add_sidecar("blob", side)
        for i in range(6):
            t = i * 500_000_000
            T = camera_pose(0.3 * i + (dx if i == 3 else 0.0), 0.1, np.deg2rad(10 * i + (yaw_deg if i == 3 else 0.0)),
                            0.4)
            if drop != "/tf":
                w.write("/tf", fx.frame_transform(T, t, "world", "camera"), t)
            noisy = np.clip(img.astype(np.float64) + noise * rng.standard_normal(img.shape), 0, 255).astype(np.uint8)
            w.write("/camera/image", fx.compressed_image(fx.encode_png(noisy if i == 2 else img), "png", t, "camera"),
                    t)
            depth = np.full((6, 8), 2.0 + (depth_dx if i == 1 else 0.0), np.float32)
            depth[0, 0] = np.inf
            w.write("/camera/depth", fx.raw_depth(depth, t, "camera"), t)
            if episode_schema:
                w.write("/episodes", pb.Episode(timestamp=timestamp(t), index=i, geodesic_m=value * i), t)
            else:
                w.write("/episodes", pb.Scalars(timestamp=timestamp(t), step=i), t)
    return path


def _status(report, topic: str) -> str:  # type: ignore[no-untyped-def]
    return report.topics.filter(report.topics["topic"] == topic)["status"][0]


def test_file_diffed_with_itself_is_clean(tmp_path: Path) -> None:
    a = _write(tmp_path / "a.mcap")
    rep = diff_files(a, a)
    assert rep.ok and set(rep.topics["status"]) == {"same"}
    assert main(["diff", str(a), str(a), "--cache", str(tmp_path / "c")]) == 0


def test_regenerated_identical_data_is_clean(tmp_path: Path) -> None:
    assert diff_files(_write(tmp_path / "a.mcap"), _write(tmp_path / "b.mcap")).ok


def test_pose_change_beyond_tolerance(tmp_path: Path) -> None:
    a = _write(tmp_path / "a.mcap")
    small = _write(tmp_path / "b.mcap", dx=0.0005)
    assert diff_files(a, small).ok, "0.5 mm is within the 1 mm default"
    big = _write(tmp_path / "c.mcap", dx=0.05)
    rep = diff_files(a, big)
    assert not rep.ok and _status(rep, "/tf") == "changed"
    assert "pose_m" in rep.topics.filter(rep.topics["topic"] == "/tf")["worst"][0]
    rot = diff_files(a, _write(tmp_path / "d.mcap", yaw_deg=1.0))
    assert _status(rot, "/tf") == "changed"
    assert main(["diff", str(a), str(big), "--cache", str(tmp_path / "c")]) == 1
    assert diff_files(a, big, Tolerance(pose_m=0.1)).ok


def test_dropped_topic_and_changed_schema(tmp_path: Path) -> None:
    a = _write(tmp_path / "a.mcap")
    rep = diff_files(a, _write(tmp_path / "b.mcap", drop="/tf"))
    assert _status(rep, "/tf") == "removed" and not rep.ok
    rep = diff_files(a, _write(tmp_path / "c.mcap", episode_schema=False))
    assert _status(rep, "/episodes") == "schema_changed" and not rep.ok


def test_images_by_psnr_depth_numeric_and_sidecars(tmp_path: Path) -> None:
    a = _write(tmp_path / "a.mcap")
    assert diff_files(a, _write(tmp_path / "b.mcap", noise=0.3)).ok, "tiny noise is above 40 dB"
    rep = diff_files(a, _write(tmp_path / "c.mcap", noise=20.0))
    assert _status(rep, "/camera/image") == "changed"
    rep = diff_files(a, _write(tmp_path / "d.mcap", depth_dx=0.01))
    assert _status(rep, "/camera/depth") == "changed"
    rep = diff_files(a, _write(tmp_path / "e.mcap", blob=b"other"))
    assert set(rep.topics["status"]) == {"same"} and not rep.ok
    assert rep.sidecars["status"][0] == "changed"


def test_numeric_tolerance_and_markdown(tmp_path: Path) -> None:
    a = _write(tmp_path / "a.mcap")
    b = _write(tmp_path / "b.mcap", value=1.0 + 1e-7)
    assert diff_files(a, b).ok
    c = _write(tmp_path / "c.mcap", value=1.01)
    rep = diff_files(a, c)
    assert _status(rep, "/episodes") == "changed"
    md = rep.to_markdown()
    assert "| `/episodes` | changed |" in md and "DIFFERENT" in md
    assert "Metadata differences" in md  # the config record differs too
    out = tmp_path / "r.md"
    assert main(["diff", str(a), str(c), "--md", str(out), "--cache", str(tmp_path / "x")]) == 1
    assert out.read_text() == md


def test_json_output_and_bad_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.mcap")
    assert main(["diff", str(a), str(a), "--json", "--cache", str(tmp_path / "x")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] is True and len(doc["topics"]) == 4
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(a.read_bytes()[:300])
    assert main(["diff", str(a), str(bad), "--cache", str(tmp_path / "x")]) == 2
    assert "truncated" in capsys.readouterr().err


def test_schema_fingerprint_ignores_unrelated_messages_of_a_shared_proto() -> None:
    from google.protobuf import descriptor_pb2

    from pipeline.diff import schema_fingerprint
    from pipeline.io.schemas import file_descriptor_set

    data = file_descriptor_set(pb.EvaluationRow.DESCRIPTOR)
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    own = next(f for f in fds.file if f.package == "gsplatvnm")
    base = {n: schema_fingerprint(n, "protobuf", data) for n in ("gsplatvnm.EvaluationRow", "gsplatvnm.SceneInfo")}
    # Another message of the same file gains a field: neither EvaluationRow nor anything it uses changed.
    other = next(m for m in own.message_type if m.name == "SceneInfo")
    other.field.add(name="extra_field", number=999, type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
                    label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
    edited = fds.SerializeToString()
    assert edited != data
    assert schema_fingerprint("gsplatvnm.EvaluationRow", "protobuf", edited) == base["gsplatvnm.EvaluationRow"]
    assert schema_fingerprint("gsplatvnm.SceneInfo", "protobuf", edited) != base["gsplatvnm.SceneInfo"]
    # Non-protobuf schemas (and unreadable ones) hash their bytes.
    assert schema_fingerprint("x", "jsonschema", b"{}") != schema_fingerprint("x", "jsonschema", b"{ }")
    assert len(schema_fingerprint("gsplatvnm.Nope", "protobuf", b"\xff\x00")) == 64
