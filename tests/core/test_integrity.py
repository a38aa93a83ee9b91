"""Verify-on-read: MCAP CRCs, manifests, quarantine, ``pipeline verify`` and decode errors as one line."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.core.cache import Cache
from pipeline.errors import InputError
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.messages import compressed_image, decode_image
from pipeline.io.schemas import pb
from tests.conftest import PLUGIN

MAGIC_LEN = 8


def _records(buf: bytes) -> list[tuple[int, int, int]]:
    out, o = [], MAGIC_LEN
    while o + 9 <= len(buf) - MAGIC_LEN:
        (n,) = struct.unpack_from("<Q", buf, o + 1)
        out.append((o, 9 + n, buf[o]))
        o += 9 + n
    return out


def _write(path: Path) -> None:
    with McapWriter(path, {"stage": "t"}) as w:
        for i in range(20):
            w.write("/fx/values", pb.Scalars(timestamp=timestamp(i), step=i, values={"v": float(i)}), i)
        w.add_metadata("extra", {"note": "a metadata record outside every chunk"})


def _flip(path: Path, offset: int, keep_mtime: bool = False) -> None:
    st = path.stat()
    b = bytearray(path.read_bytes())
    b[offset] ^= 0x5A
    path.write_bytes(bytes(b))
    if keep_mtime:  # bit rot: the content changes under the file system, size and mtime do not
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


@pytest.mark.parametrize("where, expect", [
    ("metadata", "data section CRC mismatch"),       # outside every chunk: only the DataEnd CRC covers it
    ("summary", "summary section CRC mismatch"),     # channels, schemas, indexes
    ("chunk", "corrupt"),                            # compressed messages: zstd or the chunk CRC
])
def test_a_flipped_byte_anywhere_is_one_input_error_naming_the_file(tmp_path: Path, where: str, expect: str) -> None:
    p = tmp_path / "x.mcap"
    _write(p)
    with McapReader(p) as r:
        assert len(r.read_all("/fx/values", pb.Scalars)) == 20
    recs = _records(p.read_bytes())
    opcode = {"metadata": 0x0C, "summary": 0x04, "chunk": 0x06}[where]  # Metadata, Channel, Chunk
    off, length, _ = [r for r in recs if r[2] == opcode][-1 if where == "summary" else 0]  # summary: the last
    _flip(p, off + length // 2 if where == "chunk" else off + length - 2)
    with pytest.raises(InputError) as ei:
        with McapReader(p) as r:
            r.read_all("/fx/values", pb.Scalars)
    msg = str(ei.value)
    assert str(p) in msg and expect in msg and "\n" not in msg


def test_a_damaged_image_is_an_input_error() -> None:
    from pipeline.io.messages import encode_jpeg

    good = compressed_image(encode_jpeg(np.full((8, 8, 3), 100, np.uint8)), "jpeg", 0, "frame/3")
    assert decode_image(good).shape == (8, 8, 3)
    bad = compressed_image(b"\xff\xd8 not a jpeg", "jpeg", 0, "frame/3")
    with pytest.raises(InputError, match="image 'frame/3'.*does not decode"):
        decode_image(bad)
    with pytest.raises(InputError, match=r"^x.mcap: topic '/camera/image': image 'frame/3'"):
        decode_image(bad, "x.mcap: topic '/camera/image'")


def _run(cache: Path, *args: str) -> int:
    return main(["run", "fx_sum", "--plugin", PLUGIN, *args, "--cache", str(cache)])


def _entry(cache: Path, stage: str) -> Path:
    (art,) = [a for a in Cache(cache).iter_artefacts() if a.stage == stage]
    return art.mcap


def test_a_corrupt_cached_input_is_quarantined_and_recomputed(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert _run(cache) == 0
    src = _entry(cache, "fx_source")
    digest = json.loads((src.parent / "manifest.json").read_text())["digest"]
    _flip(src, 40)
    capsys.readouterr()
    assert _run(cache) == 0  # fx_sum is found by its recipe key: the damaged input is not used, nor read
    assert "by recipe" in capsys.readouterr().err and not Cache(cache).quarantined()
    assert _run(cache, "--force", "fx_sum") == 0  # now it is needed
    err = capsys.readouterr().err
    assert "fx_source" in err and "is corrupt" in err and "quarantined" in err
    assert "[done]   fx_source" in err, "the corrupt entry was not computed again"
    (q,) = Cache(cache).quarantined()
    assert "does not match its manifest" in (q / "reason.txt").read_text()
    again = _entry(cache, "fx_source")
    assert json.loads((again.parent / "manifest.json").read_text())["digest"] == digest


def test_bit_rot_that_keeps_size_and_mtime_is_caught_by_the_crcs_and_recomputed(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert _run(cache) == 0
    src = _entry(cache, "fx_source")
    off, length, _ = next(r for r in _records(src.read_bytes()) if r[2] == 0x06)
    _flip(src, off + length // 2, keep_mtime=True)
    capsys.readouterr()
    assert _run(cache, "--force", "fx_sum") == 0  # fx_sum reads the rotten file: its CRCs fail
    err = capsys.readouterr().err
    assert "input 'src' fx_source" in err and "quarantined" in err
    assert "[done]   fx_source" in err and "[done]   fx_sum" in err
    with McapReader(_entry(cache, "fx_sum")) as r:
        assert r.first("/fx/sum", pb.Scalars).values["sum"] == 3.0  # 0 + 1 + 2, from a clean recompute


def test_verify_finds_a_planted_corruption_and_repair_quarantines_it(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert _run(cache) == 0
    assert main(["verify", "--cache", str(cache)]) == 0
    assert "2 entries verified, 0 damaged" in capsys.readouterr().out
    src = _entry(cache, "fx_source")
    _flip(src, 40, keep_mtime=True)  # invisible to the memo: verify hashes everything
    assert main(["verify", "--cache", str(cache)]) == 1
    out = capsys.readouterr().out
    assert "damaged fx_source" in out and "sha256" in out and "1 damaged" in out
    assert main(["verify", "--repair", "--cache", str(cache)]) == 0
    assert "quarantined fx_source" in capsys.readouterr().out
    assert main(["status", "--cache", str(cache)]) == 0
    assert "1 quarantined entries" in capsys.readouterr().out
    assert _run(cache) == 0  # the target itself is intact (found by its recipe key): nothing to recompute
    assert "by recipe" in capsys.readouterr().err
    assert _run(cache, "--force", "fx_sum") == 0  # needed again: computed again
    assert "[done]   fx_source" in capsys.readouterr().err
    assert main(["verify", "--cache", str(cache)]) == 0


def test_diff_of_a_corrupt_cache_file_is_exit_2_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "c"
    assert _run(cache) == 0
    src = _entry(cache, "fx_source")
    ref = tmp_path / "ref.mcap"
    ref.write_bytes(src.read_bytes())
    assert main(["diff", str(src), str(ref), "--cache", str(cache)]) == 0
    capsys.readouterr()
    # A byte of a metadata record (outside every chunk): only the manifest and the data-section CRC see it.
    off, length, _ = next(r for r in _records(src.read_bytes()) if r[2] == 0x0C)
    _flip(src, off + length - 3)
    assert main(["diff", str(src), str(ref), "--cache", str(cache)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(src) in err[0] and "manifest" in err[0]


def test_diff_checks_sidecar_files_against_their_digests(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        blob = tmp_path / d / "blob.bin"
        blob.write_bytes(bytes(range(256)) * 4)
        with McapWriter(tmp_path / d / "x.mcap") as w:
            w.write("/fx/values", pb.Scalars(timestamp=timestamp(0), values={"v": 1.0}), 0)
            w.add_sidecar("blob.bin", blob)
    a, b = tmp_path / "a" / "x.mcap", tmp_path / "b" / "x.mcap"
    assert main(["diff", str(a), str(b)]) == 0
    _flip(tmp_path / "a" / "blob.bin", 100)  # the MCAP still records the old digest
    capsys.readouterr()
    assert main(["diff", str(a), str(b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sidecar 'blob.bin'" in err[0] and "sha256" in err[0]
