"""Message schemas: the project's own (``schemas/*.proto``) and Foxglove's well-known protobuf schemas.

The ``.proto`` files under ``schemas/`` are the single source of truth; :func:`compile_schemas` (run by
``tools/gen_schemas.py``) generates the committed modules under ``pipeline/_proto/``. :func:`message_class`
resolves a fully qualified schema name (``foxglove.CompressedImage``, ``gsplatvnm.Episode``) to its class.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import Descriptor, FileDescriptor
from google.protobuf.message import Message

from pipeline._proto.gsplatvnm import gsplatvnm_pb2 as pb  # noqa: F401  (re-exported)

FOXGLOVE = (
    "CameraCalibration",
    "CompressedImage",
    "FrameTransform",
    "FrameTransforms",
    "Grid",
    "Log",
    "Odometry",
    "PointCloud",
    "PoseInFrame",
    "PosesInFrame",
    "RawImage",
    "SceneUpdate",
)


def message_class(schema_name: str) -> type[Message]:
    """The generated class of a fully qualified protobuf message name.

    Raises:
        KeyError: the name is neither a Foxglove well-known schema nor one of ``schemas/``.
    """
    pkg, _, name = schema_name.rpartition(".")
    if pkg == "foxglove" and name in FOXGLOVE:
        mod = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
        return getattr(mod, name)  # type: ignore[no-any-return]
    if pkg == "gsplatvnm" and name in pb.DESCRIPTOR.message_types_by_name:
        return getattr(pb, name)  # type: ignore[no-any-return]
    raise KeyError(f"unknown schema {schema_name!r}")


def file_descriptor_set(descriptor: Descriptor) -> bytes:
    """Serialised ``FileDescriptorSet`` of a message and all files it depends on (dependencies first).

    This is what an MCAP ``protobuf`` schema record holds, so that Foxglove and Rerun decode the messages
    without our code.
    """
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(descriptor.file)
    return fds.SerializeToString(deterministic=True)


def compile_schemas(src: Path, out: Path) -> list[Path]:
    """Generate Python modules for every ``.proto`` under ``src`` into ``out`` (needs ``grpcio-tools``).

    Returns:
        The generated ``*_pb2.py`` paths.

    Raises:
        RuntimeError: protoc reported an error.
    """
    from grpc_tools import protoc  # dev-only dependency

    inc = Path(protoc.__file__).parent / "_proto"
    protos = sorted(p.relative_to(src).as_posix() for p in src.rglob("*.proto"))
    out.mkdir(parents=True, exist_ok=True)
    rc = protoc.main(["protoc", f"-I{src}", f"-I{inc}", f"--python_out={out}", f"--pyi_out={out}", *protos])
    if rc != 0:
        raise RuntimeError(f"protoc failed on {src} (exit {rc})")
    written = []
    for rel in protos:
        py = out / rel.replace(".proto", "_pb2.py")
        written.append(py)
        d = py.parent
        while d != out.parent:
            (d / "__init__.py").touch()
            d = d.parent
    return written


def descriptor_set_from_sources(src: Path) -> descriptor_pb2.FileDescriptorSet:
    """Compile ``src/**/*.proto`` to a ``FileDescriptorSet`` (no imports included). Needs ``grpcio-tools``."""
    import tempfile

    from grpc_tools import protoc

    inc = Path(protoc.__file__).parent / "_proto"
    protos = sorted(p.relative_to(src).as_posix() for p in src.rglob("*.proto"))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "set.pb"
        rc = protoc.main(["protoc", f"-I{src}", f"-I{inc}", f"--descriptor_set_out={out}", *protos])
        if rc != 0:
            raise RuntimeError(f"protoc failed on {src} (exit {rc})")
        fds = descriptor_pb2.FileDescriptorSet()
        fds.ParseFromString(out.read_bytes())
    return fds
