"""The hloc-style matcher: hloc's data layout in, matches0 / matching_scores0 out, no torch."""
import sys
from abc import ABCMeta, abstractmethod
from copy import copy

import numpy as np
import pytest

from conftest import synthetic_pair
from makegnn_client.hloc import MaKeGNNMatcher, MaKeGNNMatcherMixin


def hloc_data(pairs):
    """What hloc's match_features.FeaturePairsDataset + DataLoader(batch_size=B) give a matcher:
    keypoints (B, N, 2), descriptors (B, D, N), scores (B, N), image_size (B, 2) as (w, h),
    image (B, 1, H, W) (only its shape is used)."""
    k0, d0, s0, k1, d1, s1 = zip(*pairs)
    w, h = (int(x) for x in s0[0])
    return {
        "keypoints0": np.stack(k0), "descriptors0": np.stack([d.T for d in d0]),
        "scores0": np.ones((len(pairs), len(k0[0])), np.float32),
        "image_size0": np.array(s0, np.float32), "image0": np.empty((len(pairs), 1, h, w), np.float32),
        "keypoints1": np.stack(k1), "descriptors1": np.stack([d.T for d in d1]),
        "scores1": np.ones((len(pairs), len(k1[0])), np.float32),
        "image_size1": np.array(s1, np.float32), "image1": np.empty((len(pairs), 1, h, w), np.float32),
    }


@pytest.fixture
def matcher(server):
    m = MaKeGNNMatcher({"address": server.address}).eval().to("cpu")
    yield m
    m.close()


def test_batch_of_one_like_hloc(matcher, client):
    pair = synthetic_pair(n=40, extra=10, seed=7)
    pred = matcher(hloc_data([pair]))
    assert pred["matches0"].shape == (1, 40) and pred["matches0"].dtype == np.int64
    assert pred["matching_scores0"].shape == (1, 40) and pred["matching_scores0"].dtype == np.float32
    assert pred["matches1"].shape == (1, 50) and pred["matching_scores1"].shape == (1, 50)
    direct = client.match(*pair)
    assert np.array_equal(pred["matches0"][0], direct.matches0)
    assert np.array_equal(pred["matching_scores0"][0], direct.scores0)
    # hloc's writer: pred["matches0"][0] -> int16, pred["matching_scores0"][0] -> float16
    assert pred["matches0"][0].astype(np.int16).shape == (40,)


def test_batch_of_three_and_sizes_from_image(matcher, client):
    pairs = [synthetic_pair(n=24, extra=4, seed=s) for s in (1, 2, 3)]
    data = hloc_data(pairs)
    del data["image_size0"], data["image_size1"]  # fall back to image0/1 shapes
    pred = matcher(data)
    assert pred["matches0"].shape == (3, 24)
    for j, p in enumerate(pairs):
        assert np.array_equal(pred["matches0"][j], client.match(*p).matches0)


def test_unbatched_and_nd_layout(server, client):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=20, seed=4)
    data = {"keypoints0": k0, "descriptors0": d0, "image_size0": s0,
            "keypoints1": k1, "descriptors1": d1, "image_size1": s1}
    m = MaKeGNNMatcher({"address": server.address, "descriptors_layout": "ND", "k": 8})
    pred = m(data)
    assert pred["matches0"].shape == (20,)
    assert np.array_equal(pred["matches0"], client.match(k0, d0, s0, k1, d1, s1, k=8).matches0)
    # "auto" recognises N x D when D != N
    auto = MaKeGNNMatcher({"address": server.address, "k": 8})(data)
    assert np.array_equal(auto["matches0"], pred["matches0"])


def test_hloc_keypoint_convention_is_clipped(matcher):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=16, seed=8)
    k0[0] = (-0.5, -0.5)  # hloc's (x + .5) * scale - .5 can fall just outside the image
    pred = matcher(hloc_data([(k0, d0, s0, k1, d1, s1)]))
    assert pred["matches0"].shape == (1, 16)


def test_missing_inputs_and_bad_conf(server):
    m = MaKeGNNMatcher({"address": server.address})
    with pytest.raises(KeyError, match="descriptors1"):
        m({"keypoints0": np.zeros((1, 0, 2)), "keypoints1": np.zeros((1, 0, 2)), "descriptors0": np.zeros((1, 32, 0))})
    with pytest.raises(KeyError, match="image_size0"):
        m({"keypoints0": np.zeros((1, 0, 2)), "keypoints1": np.zeros((1, 0, 2)),
           "descriptors0": np.zeros((1, 32, 0)), "descriptors1": np.zeros((1, 32, 0))})
    with pytest.raises(ValueError, match="unknown makegnn matcher option"):
        MaKeGNNMatcher({"adress": "x"})


def test_empty_keypoints(matcher):
    data = {"keypoints0": np.zeros((1, 0, 2)), "descriptors0": np.zeros((1, 32, 0)), "image_size0": [[64, 48]],
            "keypoints1": np.zeros((1, 5, 2)), "descriptors1": np.ones((1, 32, 5)), "image_size1": [[64, 48]]}
    pred = matcher(data)
    assert pred["matches0"].shape == (1, 0) and pred["matches1"].shape == (1, 5)
    assert np.all(pred["matches1"] == -1)


def test_works_without_torch(matcher):
    matcher(hloc_data([synthetic_pair(n=8)]))
    try:
        import torch  # noqa: F401
    except ImportError:
        assert "torch" not in sys.modules


class FakeHlocBaseModel(metaclass=ABCMeta):
    """The protocol of hloc.utils.base_model.BaseModel (minus nn.Module), to check the mixin."""

    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        self.conf = conf = {**self.default_conf, **conf}
        self.required_inputs = copy(self.required_inputs)
        self._init(conf)

    def forward(self, data):
        for key in self.required_inputs:
            assert key in data, "Missing key {} in data".format(key)
        return self._forward(data)

    @abstractmethod
    def _init(self, conf): ...

    @abstractmethod
    def _forward(self, data): ...


def test_mixin_in_an_hloc_style_base_model(server, client):
    class MaKeGNN(MaKeGNNMatcherMixin, FakeHlocBaseModel):
        pass

    # the configuration an hloc user writes in match_features.confs
    conf = {"name": "makegnn", "address": server.address, "threshold": 0.1}
    model = MaKeGNN(conf)
    pair = synthetic_pair(n=30, seed=9)
    pred = model.forward(hloc_data([pair]))
    assert np.array_equal(pred["matches0"][0], client.match(*pair, threshold=0.1).matches0)
