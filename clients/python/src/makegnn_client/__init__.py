"""Python client of the MaKeGNN matching service (makegnn.v1.Matcher).

    from makegnn_client import Client
    with Client("127.0.0.1:50051") as c:
        r = c.match(kpts0, desc0, (w0, h0), kpts1, desc1, (w1, h1))

See docs/clients.md in the repository; `makegnn_client.hloc` has the hloc-style matcher and
`makegnn_client.demo` (the `makegnn-demo` command) draws matches of two images.
"""
from ._proto import matcher_pb2 as pb
from .client import (
    OPTION_NAMES,
    Client,
    DeadlineExceededError,
    InvalidArgumentError,
    MatchError,
    MatchResult,
    ResourceExhaustedError,
    RetryPolicy,
    UnavailableError,
    build_request,
    encode_image,
    keypoint_geometry,
)

__version__ = "0.1.0"

__all__ = [
    "pb",
    "OPTION_NAMES",
    "Client",
    "MatchResult",
    "RetryPolicy",
    "MatchError",
    "InvalidArgumentError",
    "ResourceExhaustedError",
    "UnavailableError",
    "DeadlineExceededError",
    "build_request",
    "encode_image",
    "keypoint_geometry",
    "__version__",
]
