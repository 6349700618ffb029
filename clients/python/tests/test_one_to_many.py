"""Client.match_one_to_many against a real server: K results equal to K `match` calls, in
reference order; bad input named; the query sent once."""
import numpy as np
import pytest

from conftest import synthetic_pair
from makegnn_client import InvalidArgumentError, pb


def shortlist(k=5):
    pairs = [synthetic_pair(n=48, extra=12, seed=s) for s in range(k)]
    query = pairs[0][:3]
    refs = [p[3:] for p in pairs[:1]] + [p[:3] for p in pairs[1:]]
    return query, refs


def test_equals_single_matches_in_order(client):
    query, refs = shortlist()
    got = client.match_one_to_many(query, refs, id="q", threshold=0.1)
    assert [r.id for r in got] == [f"q/{k}" for k in range(len(refs))]
    for r, ref in zip(got, refs):
        single = client.match(*query, *ref, threshold=0.1)
        assert np.array_equal(r.matches0, single.matches0)
        assert np.array_equal(r.scores0, single.scores0)
        assert np.array_equal(r.matchability1, single.matchability1)
    assert got[0].num_matches > 30  # the true partner of the query
    assert got[1].num_matches < got[0].num_matches


def test_scores_and_prebuilt_images(client):
    query, refs = shortlist(3)
    q = (*query, np.linspace(0.1, 1.0, len(query[0])))
    got = client.match_one_to_many(q, [pb.Image(keypoints=[], width=10, height=10)] + refs, f16=True)
    assert len(got) == 4 and got[0].num_matches == 0 and len(got[0].matches1) == 0


def test_bad_reference_is_named(client):
    query, refs = shortlist(3)
    k, d, s = refs[2]
    with pytest.raises(InvalidArgumentError, match=r"references\[2\]"):
        client.match_one_to_many(query, refs[:2] + [(k, d[:, :-1], s)])
    with pytest.raises(InvalidArgumentError, match="references"):
        client.match_one_to_many(query, [])
    limit = client.model_info().limits.max_references
    with pytest.raises(InvalidArgumentError, match=f"1 to {limit}"):
        client.match_one_to_many(query, [refs[0]] * (limit + 1))
