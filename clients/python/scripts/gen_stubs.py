#!/usr/bin/env python3
"""Regenerate the committed gRPC stubs in src/makegnn_client/_proto/ from proto/makegnn/v1/matcher.proto.

    pip install "grpcio-tools==1.62.3"        # see below for why this version
    python clients/python/scripts/gen_stubs.py          # rewrite the stubs
    python clients/python/scripts/gen_stubs.py --check  # exit 1 if they are out of date

The stubs are committed (not generated at install time) so that installing the client needs only
grpcio, protobuf and numpy, works with build isolation and offline mirrors, and never depends on
which grpcio-tools a build environment happens to pick. They are generated with grpcio-tools
1.62.x (protoc 25, protobuf gencode 4.25): that gencode carries no runtime version gate, so it
imports under every protobuf runtime from 4.21 to the newest, and under any grpcio >= 1.50.
Newer grpcio-tools write gencode that refuses older protobuf / grpcio runtimes.

`--check` compares the *meaning* of the stubs (the serialized FileDescriptorProto and the service
methods), not their text, so it works with any grpcio-tools version; tests/test_stubs.py runs it.
"""
from __future__ import annotations

import argparse
import pathlib
import re
import shutil
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
PKG = HERE.parent / "src" / "makegnn_client" / "_proto"
PROTO_ROOT = HERE.parent.parent.parent / "proto"
PROTO = "makegnn/v1/matcher.proto"
RECOMMENDED_TOOLS = "1.62."


def _protoc(args: list[str]) -> None:
    from grpc_tools import protoc  # type: ignore[import-untyped]
    import importlib.resources

    include = str(importlib.resources.files("grpc_tools") / "_proto")
    rc = protoc.main(["grpc_tools.protoc", f"-I{PROTO_ROOT}", f"-I{include}", *args, str(PROTO_ROOT / PROTO)])
    if rc != 0:
        raise SystemExit(f"protoc failed ({rc})")


def descriptor_from_proto() -> bytes:
    """The FileDescriptorProto of the .proto as protoc compiles it now (serialized)."""
    from google.protobuf import descriptor_pb2

    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "set.pb"
        _protoc([f"--descriptor_set_out={out}"])
        fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    (fd,) = [f for f in fds.file if f.name == PROTO]
    return fd.SerializeToString(deterministic=True)


def _normalized(fd):
    """Drop what protoc adds to a descriptor set but not to gencode (json_name), in place."""

    def walk(msgs):
        for m in msgs:
            for f in m.field:
                f.ClearField("json_name")
            walk(m.nested_type)

    walk(fd.message_type)
    return fd


def check() -> list[str]:
    """Problems that make the committed stubs differ from the .proto (empty: up to date)."""
    from google.protobuf import descriptor_pb2

    sys.path.insert(0, str(PKG.parent.parent))
    from makegnn_client._proto import matcher_pb2, matcher_pb2_grpc

    problems = []
    want = _normalized(descriptor_pb2.FileDescriptorProto.FromString(descriptor_from_proto()))
    have = _normalized(descriptor_pb2.FileDescriptorProto.FromString(matcher_pb2.DESCRIPTOR.serialized_pb))
    if want != have:
        problems.append(f"{PKG / 'matcher_pb2.py'} does not match {PROTO}")
    src = (PKG / "matcher_pb2_grpc.py").read_text()
    for svc in want.service:
        for m in svc.method:
            path = f"/{want.package}.{svc.name}/{m.name}"
            if f"'{path}'" not in src:
                problems.append(f"matcher_pb2_grpc.py lacks {path}")
    if not hasattr(matcher_pb2_grpc, "MatcherStub"):
        problems.append("matcher_pb2_grpc.py lacks MatcherStub")
    return problems


def generate() -> None:
    import grpc_tools  # type: ignore[import-untyped]
    from importlib.metadata import version

    v = version("grpcio-tools")
    if not v.startswith(RECOMMENDED_TOOLS):
        print(
            f"warning: grpcio-tools {v}; the committed stubs use {RECOMMENDED_TOOLS}x so that they import "
            "under old and new protobuf runtimes (newer gencode pins its runtime)",
            file=sys.stderr,
        )
    del grpc_tools
    with tempfile.TemporaryDirectory() as tmp:
        _protoc([f"--python_out={tmp}", f"--pyi_out={tmp}", f"--grpc_python_out={tmp}"])
        gen = pathlib.Path(tmp) / "makegnn" / "v1"
        PKG.mkdir(parents=True, exist_ok=True)
        for name in ("matcher_pb2.py", "matcher_pb2.pyi", "matcher_pb2_grpc.py"):
            text = (gen / name).read_text()
            # protoc writes absolute imports of the proto package (`from makegnn.v1 import ...`);
            # the stubs live inside makegnn_client._proto, so import relatively.
            text = re.sub(r"^from makegnn\.v1 import (\w+)", r"from . import \1", text, flags=re.M)
            (PKG / name).write_text(text)
    print(f"wrote stubs to {PKG} (grpcio-tools {v})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="exit 1 if the committed stubs are out of date")
    a = ap.parse_args()
    if a.check:
        problems = check()
        for p in problems:
            print(p, file=sys.stderr)
        if problems:
            print("run: python clients/python/scripts/gen_stubs.py", file=sys.stderr)
            return 1
        print("stubs up to date")
        return 0
    generate()
    return 0


if __name__ == "__main__":
    sys.exit(main())
