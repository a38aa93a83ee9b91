"""MCAP artefact I/O: round trips, embedded schemas, sidecars, and Rerun's converter on our files."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pipeline.errors import InputError
from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb


def _png(rng: np.random.Generator) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _write_demo(path: Path) -> None:
    rng = np.random.default_rng(0)
    K = np.array([[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]])
    with McapWriter(path, {"stage": "demo", "config": {"a": 1}}) as w:
        for i in range(5):
            t = i * 500_000_000
            T = np.eye(4)
            T[:3, 3] = (0.1 * i, 0.0, 0.4)
            w.write("/camera/image", fx.compressed_image(_png(rng), "png", t, "camera"), t)
            w.write("/camera/calibration", fx.camera_calibration(K, 32, 24, t, "camera"), t)
            w.write("/tf", fx.frame_transform(T, t, "world", "camera"), t)
            w.write("/episodes", pb.Episode(timestamp=timestamp(t), index=i), t)


def test_round_trip_and_embedded_schemas(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    _write_demo(p)
    with McapReader(p, {"/camera/image": "foxglove.CompressedImage", "/episodes": "gsplatvnm.Episode"}) as r:
        assert r.counts == {"/camera/image": 5, "/camera/calibration": 5, "/tf": 5, "/episodes": 5}
        eps = r.read_all("/episodes", pb.Episode)
        assert [e.index for e in eps] == list(range(5))
        assert r.artefact_info() == {"stage": "demo", "config": {"a": 1}}
        (img,) = [m for _, m in r.messages("/camera/image")][:1]
        assert isinstance(img, CompressedImage) and img.format == "png"
        cal = r.first("/camera/calibration", CameraCalibration)
        assert list(cal.K)[:3] == [20.0, 0.0, 16.0]
        tf = r.first("/tf", FrameTransform)
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera")
    # A generic decoder that knows nothing of our code decodes every channel from the embedded schemas.
    with open(p, "rb") as f:
        names = {s.name for s, _c, _m, _d in make_reader(f, decoder_factories=[DecoderFactory()])
                 .iter_decoded_messages()}
    assert names == {"foxglove.CompressedImage", "foxglove.CameraCalibration", "foxglove.FrameTransform",
                     "gsplatvnm.Episode"}


def test_same_content_gives_identical_bytes(tmp_path: Path) -> None:
    _write_demo(tmp_path / "a.mcap")
    _write_demo(tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_sidecar_hash_is_checked(tmp_path: Path) -> None:
    blob = tmp_path / "model.ply"
    blob.write_bytes(b"ply\n" + bytes(range(200)))
    p = tmp_path / "s.mcap"
    with McapWriter(p) as w:
        digest = w.add_sidecar("splat", blob, "application/x-ply")
        w.write("/x", pb.Scalars(timestamp=timestamp(0)), 0)
    with McapReader(p) as r:
        assert r.sidecars()["splat"]["sha256"] == digest
        assert r.sidecar("splat") == blob
        blob.write_bytes(b"tampered")
        with pytest.raises(InputError, match="does not match its sha256"):
            r.sidecar("splat")
        with pytest.raises(InputError, match="no sidecar named 'mesh'"):
            r.sidecar("mesh")


def test_writer_error_leaves_no_file(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError), McapWriter(p) as w:
        w.write("/x", pb.Scalars(timestamp=timestamp(0)), 0)
        raise RuntimeError("boom")
    assert not p.exists()


def test_topic_schema_is_fixed(tmp_path: Path) -> None:
    with McapWriter(tmp_path / "x.mcap") as w:
        w.write("/x", pb.Scalars(timestamp=timestamp(0)), 0)
        with pytest.raises(TypeError, match="carries gsplatvnm.Scalars"):
            w.write("/x", pb.Episode(), 1)


def _rerun() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else (shutil.which("rerun") or "rerun")


def test_rerun_converts_and_verifies(tmp_path: Path) -> None:
    p = tmp_path / "a.mcap"
    _write_demo(p)
    rrd = tmp_path / "a.rrd"
    env = {"RERUN_ANALYTICS": "0", "PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin"}
    conv = subprocess.run([_rerun(), "mcap", "convert", str(p), "-o", str(rrd)], capture_output=True, text=True,
                          timeout=120, env=env)
    assert conv.returncode == 0, conv.stderr
    assert rrd.stat().st_size > 1000
    ver = subprocess.run([_rerun(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120,
                         env=env)
    assert ver.returncode == 0, ver.stdout + ver.stderr
