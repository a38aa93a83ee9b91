"""The generated protobuf code in pipeline/_proto must match schemas/*.proto exactly."""

from __future__ import annotations

from google.protobuf import descriptor_pb2

from pipeline.io.schemas import descriptor_set_from_sources, message_class, pb
from tests.conftest import ROOT


def test_generated_code_matches_proto_sources() -> None:
    fds = descriptor_set_from_sources(ROOT / "schemas")
    by_name = {f.name: f for f in fds.file}
    committed = descriptor_pb2.FileDescriptorProto()
    pb.DESCRIPTOR.CopyToProto(committed)
    source = by_name[pb.DESCRIPTOR.name]
    # CopyToProto drops source info and json names; compare the parts that define the wire format and names.
    source.ClearField("source_code_info")
    for msg in source.message_type:
        for f in msg.field:
            f.ClearField("json_name")
        for nested in msg.nested_type:
            for f in nested.field:
                f.ClearField("json_name")
    assert committed.SerializeToString(deterministic=True) == source.SerializeToString(deterministic=True), (
        "pipeline/_proto is stale: run `python tools/gen_schemas.py`"
    )
    assert set(by_name) == {pb.DESCRIPTOR.name}, "a .proto under schemas/ has no generated module"


def test_message_class_resolves_foxglove_and_own_names() -> None:
    assert message_class("foxglove.CompressedImage").DESCRIPTOR.full_name == "foxglove.CompressedImage"
    assert message_class("gsplatvnm.Episode") is pb.Episode
    import pytest

    with pytest.raises(KeyError):
        message_class("gsplatvnm.Nope")
