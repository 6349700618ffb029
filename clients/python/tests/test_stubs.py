"""The committed stubs match proto/makegnn/v1/matcher.proto (scripts/gen_stubs.py --check)."""
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "scripts"))


def test_stubs_up_to_date():
    pytest.importorskip("grpc_tools", reason="grpcio-tools (pip install -e clients/python[test])")
    import gen_stubs

    assert gen_stubs.check() == [], "stale stubs: run python clients/python/scripts/gen_stubs.py"


def test_stubs_import_relatively():
    from makegnn_client._proto import matcher_pb2, matcher_pb2_grpc

    assert matcher_pb2.DESCRIPTOR.name == "makegnn/v1/matcher.proto"
    assert hasattr(matcher_pb2_grpc, "MatcherStub")
    assert "makegnn.v1" not in sys.modules  # no top-level `makegnn` package needed
