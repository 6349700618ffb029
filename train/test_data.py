"""Tests of data.py's full-noise share (run by .ci/run: ``python -m pytest -q train``)."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import data as D  # noqa: E402


def _same(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in ("img0", "img1", "kpts0", "desc0", "H"))


def test_full_noise_share_picks_one_of_the_two_noises_per_pair(photos):
    n = 128
    picked, differ = [], []
    for i in range(8):
        clean = D.make_pair(photos, i, 5, n)
        full = D.make_pair(photos, i, 5, n, clean=False)
        assert np.array_equal(clean["H"], full["H"])  # the geometry is the same draw
        differ.append(not np.array_equal(clean["img1"], full["img1"])
                      or not np.array_equal(clean["img0"], full["img0"]))
        assert _same(D.make_pair(photos, i, 5, n, full_noise=0.0), clean)
        assert _same(D.make_pair(photos, i, 5, n, full_noise=1.0), full)
        half = D.make_pair(photos, i, 5, n, full_noise=0.5)
        want_full = np.random.default_rng([5, i, 1]).uniform() < 0.5
        assert _same(half, full if want_full else clean)
        picked.append(want_full)
    assert any(picked) and not all(picked)  # both kinds occur among these 8 pairs
    assert sum(differ) >= 4  # the two noises differ (a view without Gaussian noise need not)
    # the held-out set's pairs (clean=False) are full-noise whatever the share
    assert _same(D.make_pair(photos, 3, 5, n, clean=False, full_noise=0.5),
                 D.make_pair(photos, 3, 5, n, clean=False))


def test_share_is_part_of_the_cache_identity(photos, tmp_path):
    assert D.shard_meta(2, 512) == [2, 512, D.SHARD, D.DATA_VERSION]
    assert D.shard_meta(2, 512, 0.5) == [2, 512, D.SHARD, D.DATA_VERSION, 500]
    assert D.train_cache(512, 2, "v4").endswith(f"n512_s2_p4_d{D.DATA_VERSION}")
    assert D.train_cache(512, 2, "v4", 0.25).endswith(f"n512_s2_p4_d{D.DATA_VERSION}_f250")
    cache = str(tmp_path)
    D.write_shard(cache, 0, photos, 5, 64, full_noise=0.5)
    assert D.shard_ready(cache, 0, 5, 64, 0.5)
    assert not D.shard_ready(cache, 0, 5, 64, 0.0)
    assert not D.shard_ready(cache, 0, 5, 64, 0.25)
    # data.py gen keeps a shard made with its parameters and remakes one made with others
    assert not D.ensure_shard(cache, 0, photos, 5, 64, 0.5)
    assert D.ensure_shard(cache, 0, photos, 5, 64, 0.25)
    assert D.shard_ready(cache, 0, 5, 64, 0.25)


@pytest.mark.parametrize("text", ["-0.1", "1.5", "half", "nan"])
def test_noise_share_refuses_what_is_not_a_share(text):
    with pytest.raises(argparse.ArgumentTypeError):
        D.noise_share(text)


def test_noise_share_accepts_shares():
    assert D.noise_share("0") == 0.0
    assert D.noise_share("0.5") == 0.5
    assert D.noise_share("1") == 1.0
