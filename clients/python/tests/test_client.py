"""Client against a real `makegnn serve` (tiny fixture model)."""
import threading

import grpc
import numpy as np
import pytest

from conftest import DIM, synthetic_pair
from makegnn_client import (
    Client,
    DeadlineExceededError,
    InvalidArgumentError,
    MatchResult,
    ResourceExhaustedError,
    RetryPolicy,
)


def check_structure(r: MatchResult, n0: int, n1: int):
    assert r.matches0.shape == (n0,) and r.matches0.dtype == np.int32
    assert r.matches1.shape == (n1,) and r.matches1.dtype == np.int32
    for a in (r.scores0, r.matchability0):
        assert a.shape == (n0,) and a.dtype == np.float32
    for a in (r.scores1, r.matchability1):
        assert a.shape == (n1,) and a.dtype == np.float32
    for s in (r.scores0, r.scores1, r.matchability0, r.matchability1):
        assert np.all((s >= 0) & (s <= 1))
    assert np.all((r.matches0 >= -1) & (r.matches0 < n1))
    assert np.all((r.matches1 >= -1) & (r.matches1 < n0))
    # mutual: i -> j implies j -> i, and the same score on both sides
    i = np.flatnonzero(r.matches0 >= 0)
    assert np.array_equal(r.matches1[r.matches0[i]], i)
    assert np.array_equal(np.sort(np.flatnonzero(r.matches1 >= 0)), np.sort(r.matches0[i]))
    np.testing.assert_allclose(r.scores0[i], r.scores1[r.matches0[i]])
    assert np.all(r.scores0[r.matches0 < 0] == 0)


def test_health_and_model_info(client):
    assert client.health() == "SERVING"
    assert client.health("makegnn.v1.Matcher") == "SERVING"
    info = client.model_info()
    assert info.name == "tiny_makegnn" and info.descriptor_dim == DIM
    assert info.limits.stream_window > 0


def test_match_round_trip(client):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=64, extra=16)
    r = client.match(k0, d0, s0, k1, d1, s1, id="pair-1")
    assert r.id == "pair-1" and r.attempts == 1
    check_structure(r, 64, 80)
    # the synthetic pair's answer is known: i <-> i, distractors unmatched
    assert np.array_equal(r.matches0, np.arange(64))
    assert np.all(r.matches1[64:] == -1)
    assert r.pairs().shape == (64, 2) and r.num_matches == 64
    assert r.compute_us > 0 and r.batch_size >= 1 and r.sinkhorn_iterations >= 1
    # deterministic
    r2 = client.match(k0, d0, s0, k1, d1, s1)
    assert np.array_equal(r.matches0, r2.matches0) and np.array_equal(r.scores0, r2.scores0)


def test_options_and_sampled_indices(client):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=48, extra=8, seed=1)
    r = client.match(k0, d0, s0, k1, d1, s1, return_sampled_indices=True, k=10, sinkhorn_iterations=5)
    info = client.model_info()
    assert len(r.sampled) == info.bcas_layers
    for a, b in r.sampled:
        assert len(set(a.tolist())) == 10 and len(set(b.tolist())) == 10
        assert a.max() < 48 and b.max() < 56
    assert r.sinkhorn_iterations <= 5
    none = client.match(k0, d0, s0, k1, d1, s1, threshold=1.0)
    assert none.num_matches == 0
    with pytest.raises(TypeError, match="unknown match option"):
        client.match(k0, d0, s0, k1, d1, s1, treshold=0.5)


def test_f16_descriptors(client):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=40, seed=2)
    # values exactly representable in f16: both encodings must give identical results
    d0, d1 = d0.astype(np.float16).astype(np.float32), d1.astype(np.float16).astype(np.float32)
    a = client.match(k0, d0, s0, k1, d1, s1)
    b = client.match(k0, d0, s0, k1, d1, s1, f16=True)
    assert np.array_equal(a.matches0, b.matches0) and np.array_equal(a.scores0, b.scores0)
    with Client(client.address, f16=True) as c16:
        assert np.array_equal(c16.match(k0, d0, s0, k1, d1, s1).matches0, a.matches0)


def test_empty_image(client):
    k0, d0, s0, _, _, s1 = synthetic_pair(n=10)
    r = client.match(k0, d0, s0, np.zeros((0, 2)), np.zeros((0, DIM)), s1)
    check_structure(r, 10, 0)
    assert np.all(r.matches0 == -1)


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda p: (p[0] + 10_000, *p[1:]), "invalid image0.keypoints"),
        (lambda p: (p[0], p[1][:, :16], *p[2:]), "invalid image0.descriptors.f32_le"),
        (lambda p: (*p[:5], (0, 480)), "invalid image1.image_size"),
    ],
)
def test_bad_input_is_invalid_argument(client, mutate, field):
    p = mutate(synthetic_pair(n=8))
    with pytest.raises(InvalidArgumentError) as e:
        client.match(*p)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.details.startswith(field), e.value.details
    assert e.value.attempts == 1  # never retried
    assert "INVALID_ARGUMENT" in str(e.value)
    assert isinstance(e.value, ValueError)


def test_bad_option_is_invalid_argument(client):
    with pytest.raises(InvalidArgumentError, match="options.threshold"):
        client.match(*synthetic_pair(n=8), threshold=2.0)
    with pytest.raises(InvalidArgumentError, match="options.prune_threshold"):
        client.match(*synthetic_pair(n=8), prune_threshold=1.0)


def test_pruning_leaves_pruned_points_unmatched(client):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=64, extra=8, seed=3)
    info = client.model_info()
    assert info.default_prune_threshold == 0.0
    full = client.match(k0, d0, s0, k1, d1, s1, threshold=0.0)
    # At the median matchability about half the points leave: fewer matches.
    mid = float(np.median(np.concatenate([full.matchability0, full.matchability1])))
    pruned = client.match(k0, d0, s0, k1, d1, s1, threshold=0.0, prune_threshold=mid)
    assert 0 < pruned.num_matches < full.num_matches
    same = client.match(k0, d0, s0, k1, d1, s1, threshold=0.0, prune_threshold=1e-9)
    assert np.array_equal(same.matches0, full.matches0) and np.array_equal(same.scores0, full.scores0)


def test_early_exit_reports_the_layers_run(client):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=64, extra=8, seed=4)
    info = client.model_info()
    assert info.default_exit_confidence == 0.0
    full = client.match(k0, d0, s0, k1, d1, s1)
    assert full.layers_run == info.bcas_layers
    # A share of 1 exits only if every point is confident: this pair runs every layer, unchanged.
    never = client.match(k0, d0, s0, k1, d1, s1, exit_confidence=1.0)
    assert never.layers_run == info.bcas_layers
    assert np.array_equal(never.matches0, full.matches0) and np.array_equal(never.scores0, full.scores0)
    with pytest.raises(InvalidArgumentError, match="options.exit_confidence"):
        client.match(k0, d0, s0, k1, d1, s1, exit_confidence=1.5)


def test_local_shape_errors(client):
    k0, d0, s0, k1, d1, s1 = synthetic_pair(n=8)
    with pytest.raises(ValueError, match="hloc stores D x N"):
        client.match(k0, d0.T, s0, k1, d1, s1)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        client.match(k0.reshape(-1), d0, s0, k1, d1, s1)
    with pytest.raises(ValueError, match="width, height"):
        client.match(k0, d0, (640,), k1, d1, s1)


def test_deadline_exceeded(client):
    big = synthetic_pair(n=2048, extra=512, seed=3)
    with pytest.raises(DeadlineExceededError) as e:
        client.match(*big, timeout=0.01)
    assert e.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert e.value.attempts == 1  # DEADLINE_EXCEEDED is not retried
    # the server is fine afterwards
    assert client.match(*synthetic_pair(n=8)).num_matches == 8


def test_match_many_stream(client):
    n_pairs, window = 120, 6
    pulled = [0]
    outstanding = []
    yielded = [0]

    def pairs():
        for i in range(n_pairs):
            pulled[0] += 1
            outstanding.append(pulled[0] - yielded[0])
            yield synthetic_pair(n=16 + i % 16, extra=4, seed=100 + i)

    got = []
    for index, r in client.match_many(pairs(), window=window):
        yielded[0] += 1
        got.append(index)
        assert r.id == str(index)
        n = 16 + index % 16
        check_structure(r, n, n + 4)
        assert r.num_matches >= n - 1
    assert got == list(range(n_pairs))  # ordered
    assert max(outstanding) <= window  # bounded in-flight window
    # same answers as one call each
    for i in (0, 57, 119):
        single = client.match(*synthetic_pair(n=16 + i % 16, extra=4, seed=100 + i))
        many = dict(client.match_many([synthetic_pair(n=16 + i % 16, extra=4, seed=100 + i)]))[0]
        assert np.array_equal(single.matches0, many.matches0) and np.array_equal(single.scores0, many.scores0)


def test_match_many_unordered_dicts_and_errors(client):
    pairs = [dict(zip(("kpts0", "desc0", "size0", "kpts1", "desc1", "size1"), synthetic_pair(n=12, seed=i)), id=f"p{i}")
             for i in range(20)]
    pairs[7]["kpts0"] = pairs[7]["kpts0"] - 1000  # outside the image
    out = dict(client.match_many(pairs, ordered=False, return_exceptions=True, k=4))
    assert sorted(out) == list(range(20))
    assert isinstance(out[7], InvalidArgumentError) and out[7].id == "p7"
    assert "image0.keypoints" in out[7].details
    assert all(out[i].id == f"p{i}" and out[i].num_matches > 0 for i in range(20) if i != 7)
    with pytest.raises(InvalidArgumentError):
        list(client.match_many(pairs))
    assert list(client.match_many([])) == []


def test_match_many_options_reach_request_messages(client):
    from makegnn_client import build_request

    pair = synthetic_pair(n=24, extra=4, seed=7)
    top = client.match(*pair, threshold=0.0)
    cut = float(np.median(top.scores0[top.matches0 >= 0]))
    want = client.match(*pair, threshold=cut)
    assert 0 < want.num_matches < top.num_matches
    plain = build_request(*pair, id="a")
    own = build_request(*pair, id="b", threshold=0.0)  # a message's own option wins
    out = dict(client.match_many([plain, own], threshold=cut))
    assert np.array_equal(out[0].matches0, want.matches0)
    assert np.array_equal(out[1].matches0, top.matches0)


def test_match_many_stops_early(client):
    it = client.match_many((synthetic_pair(n=8, seed=i) for i in range(10_000)), window=4)
    first = [next(it) for _ in range(3)]
    it.close()  # cancels the stream: the remaining pairs are never read
    assert [i for i, _ in first] == [0, 1, 2]


def _burst(address, retry, n_threads=6, n=512):
    results, errors = [], []
    pair = synthetic_pair(n=n, extra=n // 4, seed=5)

    def one():
        with Client(address, retry=retry, timeout=30) as c:
            try:
                results.append(c.match(*pair))
            except Exception as e:  # noqa: BLE001
                errors.append(e)

    threads = [threading.Thread(target=one) for _ in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results, errors


def test_overload_without_retries_is_resource_exhausted(tight_server):
    results, errors = _burst(tight_server.address, RetryPolicy(max_attempts=1), n=1024)
    assert errors, "expected the 1-request queue to overflow"
    assert all(isinstance(e, ResourceExhaustedError) for e in errors), errors
    assert all(e.code == grpc.StatusCode.RESOURCE_EXHAUSTED for e in errors)


def test_overload_retries_succeed(tight_server):
    retry = RetryPolicy(max_attempts=30, initial_backoff=0.02, max_backoff=0.2)
    results, errors = _burst(tight_server.address, retry)
    assert not errors, errors
    assert len(results) == 6
    assert max(r.attempts for r in results) > 1, "expected some calls to be retried"
    assert len({tuple(r.matches0) for r in results}) == 1


def test_overload_stream_retries_succeed(tight_server):
    retry = RetryPolicy(max_attempts=30, initial_backoff=0.02, max_backoff=0.2)
    with Client(tight_server.address, retry=retry) as c:
        out = list(c.match_many((synthetic_pair(n=256, extra=32, seed=i) for i in range(16)), window=8))
    assert [i for i, _ in out] == list(range(16))
    assert max(r.attempts for _, r in out) > 1, "expected in-stream RESOURCE_EXHAUSTED retries"
    assert all(r.num_matches > 0 for _, r in out)
