"""makegnn-match-pairs against real servers: hloc's file formats, fan-out over replicas, a replica
killed mid-run, resume, shards and merge, SIGTERM."""
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from conftest import DIM, Server  # noqa: E402
from makegnn_client import Client  # noqa: E402
from makegnn_client.match_pairs import (  # noqa: E402
    main,
    match_pairs,
    merge,
    names_to_pair,
    read_pairs,
    resolve_servers,
    select_shard,
    unique_pairs,
)

W, H = 640, 480


# ---------------------------------------------------------------- files as hloc writes them


def write_hloc_features(path, images, as_half=True):
    """hloc.extract_features' writer: one group per image name, every float32 array stored as
    float16 when as_half (keypoints too), descriptors (D, N), image_size (w, h) as integers."""
    with h5py.File(str(path), "a", libver="latest") as fd:
        for name, (kpts, desc, scores) in images.items():
            pred = {
                "keypoints": kpts.astype(np.float32),
                "descriptors": desc.T.astype(np.float32),
                "scores": scores.astype(np.float32),
                "image_size": np.array([W, H]),
            }
            if as_half:
                for k in pred:
                    if pred[k].dtype == np.float32:
                        pred[k] = pred[k].astype(np.float16)
            if name in fd:
                del fd[name]
            grp = fd.create_group(name)
            for k, v in pred.items():
                grp.create_dataset(k, data=v)


def hloc_find_pair(hfile, name0, name1):
    """hloc.utils.io.find_pair."""
    pair = names_to_pair(name0, name1)
    if pair in hfile:
        return pair, False
    pair = names_to_pair(name1, name0)
    if pair in hfile:
        return pair, True
    raise ValueError(f"Could not find pair {(name0, name1)}")


def hloc_get_matches(path, name0, name1):
    """hloc.utils.io.get_matches: (M, 2) matches and (M,) scores of a pair, either order."""
    with h5py.File(str(path), "r", libver="latest") as hfile:
        pair, reverse = hloc_find_pair(hfile, name0, name1)
        matches = hfile[pair]["matches0"].__array__()
        scores = hfile[pair]["matching_scores0"].__array__()
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    scores = scores[idx]
    return matches, scores


def scene(images=10, world=240, seen=90, extra=20, seed=0):
    """Images of one synthetic scene: each sees a random subset of the world's points, shifted,
    with perturbed descriptors, plus distractors. Names live in folders, as hloc's often do."""
    rng = np.random.default_rng(seed)
    pts = rng.random((world, 2)) * [W - 60, H - 60] + 30
    desc = rng.random((world, DIM)) - 0.5
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    out = {}
    for j in range(images):
        idx = rng.choice(world, seen, replace=False)
        k = np.concatenate([pts[idx] + rng.normal(0, 0.5, (seen, 2)) + [j % 3, j % 2], rng.random((extra, 2)) * [W, H]])
        d = np.concatenate([desc[idx] + 0.04 * (rng.random((seen, DIM)) - 0.5), rng.random((extra, DIM)) - 0.5])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out[f"seq{j % 2}/img{j:03d}.jpg"] = (np.clip(k, 0, [W, H]), d, rng.random(len(k)))
    return out


def exhaustive(names):
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def write_pairs(path, pairs):
    with open(path, "w") as f:
        for a, b in pairs:
            f.write(f"{a} {b}\n")


def direct(client, feats_path, a, b):
    """The pair matched by one plain Match call on what the file holds."""
    with h5py.File(feats_path, "r") as fd:
        g0, g1 = fd[a], fd[b]
        k0, d0 = g0["keypoints"][()].astype(np.float32), g0["descriptors"][()].T
        k1, d1 = g1["keypoints"][()].astype(np.float32), g1["descriptors"][()].T
        s0, s1 = g0["scores"][()].astype(np.float32), g1["scores"][()].astype(np.float32)
    return client.match(k0, d0, (W, H), k1, d1, (W, H), keypoint_scores0=s0, keypoint_scores1=s1)


def assert_matches_equal(matches_path, feats_path, client, pairs):
    for a, b in pairs:
        m, s = hloc_get_matches(matches_path, a, b)
        r = direct(client, feats_path, a, b)
        assert np.array_equal(m, r.pairs()), (a, b)
        assert np.allclose(s, r.scores0[r.matches0 >= 0].astype(np.float16)), (a, b)


@pytest.fixture(scope="module")
def replicas():
    a = Server("--workers", "1", "--threads-per-worker", "1")
    b = Server("--workers", "1", "--threads-per-worker", "1")
    yield a, b
    a.stop()
    b.stop()


@pytest.fixture(scope="module")
def feats(tmp_path_factory):
    path = tmp_path_factory.mktemp("feats") / "feats-sift.h5"
    write_hloc_features(path, scene())
    return str(path)


def names_of(feats_path):
    with h5py.File(feats_path, "r") as fd:
        out = []
        fd.visititems(lambda k, v: out.append(k) if isinstance(v, h5py.Group) and "keypoints" in v else None)
    return sorted(out)


# -------------------------------------------------------------------------------- the tests


def test_pairs_file_parsing_and_shards(tmp_path):
    p = tmp_path / "pairs.txt"
    p.write_text("a b\n\n# comment\nb a\nc a\na b\nb c\n")
    pairs = unique_pairs(read_pairs(str(p)))
    assert pairs == [("a", "b"), ("c", "a"), ("b", "c")]
    assert select_shard(pairs, (0, 2)) + select_shard(pairs, (1, 2)) == [pairs[0], pairs[2], pairs[1]]
    (tmp_path / "bad.txt").write_text("a b c\n")
    with pytest.raises(ValueError, match="two image names"):
        read_pairs(str(tmp_path / "bad.txt"))
    assert names_to_pair("seq0/img1.jpg", "seq1/img2.jpg") == "seq0-img1.jpg/seq1-img2.jpg"


def test_server_names_resolve_to_one_replica_per_address():
    assert resolve_servers(["127.0.0.1:5000", "10.0.0.2:5001"]) == [("127.0.0.1:5000", None), ("10.0.0.2:5001", None)]
    got = resolve_servers(["localhost:5000"])
    assert got and all(t.endswith(":5000") for t, _ in got)
    if len(got) > 1:  # localhost with both IPv4 and IPv6 answers: one replica each, TLS name kept
        assert all(name == "localhost" for _, name in got)
    assert resolve_servers(["localhost:5000"], resolve=False) == [("localhost:5000", None)]
    with pytest.raises(ValueError, match="HOST:PORT"):
        resolve_servers(["localhost"])


def test_two_replicas_write_what_hloc_reads(replicas, feats, tmp_path):
    a, b = replicas
    names = names_of(feats)
    pairs = exhaustive(names)
    pairs_file = tmp_path / "pairs.txt"
    write_pairs(pairs_file, pairs + [(y, x) for x, y in pairs[:5]])  # reversed repeats are one pair
    out = tmp_path / "matches.h5"
    rc = main(["--features", feats, "--pairs", str(pairs_file), "--matches", str(out),
               "--server", a.address, "--server", b.address, "--no-progress", "--flush-every", "8"])
    assert rc == 0
    with h5py.File(out, "r") as fd:
        key = names_to_pair(*pairs[0])
        assert fd[key]["matches0"].dtype == np.int16 and fd[key]["matching_scores0"].dtype == np.float16
        assert fd[key]["matches0"].shape == (110,)
        assert sum(1 for k in fd for _ in fd[k]) == len(pairs)
    with Client(a.address) as c:
        assert_matches_equal(out, feats, c, pairs)
        m, _ = hloc_get_matches(out, pairs[3][1], pairs[3][0])  # the reversed lookup hloc does
        assert len(m) > 20
    # a rerun against one replica finds everything written
    rc = main(["--features", feats, "--pairs", str(pairs_file), "--matches", str(out),
               "--server", a.address, "--no-progress"])
    assert rc == 0


def test_threshold_reaches_the_server(replicas, feats, tmp_path):
    a, _ = replicas
    pairs = exhaustive(names_of(feats))[:4]
    pairs_file = tmp_path / "pairs.txt"
    write_pairs(pairs_file, pairs)
    counts = {}
    for t in ("0.05", "0.95"):
        out = tmp_path / f"matches_{t}.h5"
        assert main(["--features", feats, "--pairs", str(pairs_file), "--matches", str(out),
                     "--server", a.address, "--no-progress", "--threshold", t]) == 0
        counts[t] = sum(len(hloc_get_matches(out, x, y)[0]) for x, y in pairs)
        for x, y in pairs:
            assert np.all(hloc_get_matches(out, x, y)[1] > float(t) - 1e-3)
    assert counts["0.95"] < counts["0.05"]


def test_fan_out_spreads_and_rerun_computes_nothing(replicas, feats, tmp_path):
    a, b = replicas
    pairs = exhaustive(names_of(feats))
    out = str(tmp_path / "m.h5")
    s = match_pairs(feats, pairs, out, [a.address, b.address], progress=False, flush_every=4, window=2)
    assert s.computed == len(pairs) and not s.failed and not s.interrupted
    assert set(s.per_replica) == {a.address, b.address} and min(s.per_replica.values()) > 0
    again = match_pairs(feats, pairs, out, [a.address, b.address], progress=False)
    assert again.computed == 0 and again.skipped == len(pairs)


def test_replica_killed_mid_run_loses_no_pair(feats, tmp_path):
    a = Server("--workers", "1", "--threads-per-worker", "1")
    b = Server("--workers", "1", "--threads-per-worker", "1")
    try:
        pairs = exhaustive(names_of(feats))
        out = str(tmp_path / "m.h5")
        killed = []

        def kill_b(written):
            if not killed and written >= 4:
                b.proc.kill()
                killed.append(written)

        s = match_pairs(feats, pairs, out, [a.address, b.address], progress=False, flush_every=2, window=2,
                        on_written=kill_b)
        assert killed and killed[0] < len(pairs)
        assert s.computed == len(pairs) and not s.failed and not s.interrupted
        assert s.per_replica.get(a.address, 0) > 0
        with Client(a.address) as c:
            assert_matches_equal(out, feats, c, pairs)
    finally:
        a.stop()
        b.stop()


def test_interrupted_run_resumes_where_it_stopped(replicas, feats, tmp_path):
    a, _ = replicas
    pairs = exhaustive(names_of(feats))
    out = str(tmp_path / "m.h5")
    stop = threading.Event()

    def stop_early(written):
        if written >= 6:
            stop.set()

    first = match_pairs(feats, pairs, out, [a.address], progress=False, flush_every=3, window=1, stop=stop,
                        on_written=stop_early)
    assert first.interrupted and 6 <= first.computed < len(pairs)
    with h5py.File(out, "r") as fd:  # readable, holding exactly what was reported written
        assert sum(1 for k in fd for _ in fd[k]) == first.computed
    second = match_pairs(feats, pairs, out, [a.address], progress=False)
    assert second.skipped == first.computed and second.computed == len(pairs) - first.computed
    with Client(a.address) as c:
        assert_matches_equal(out, feats, c, pairs)


def test_shards_merge_into_the_single_run(replicas, feats, tmp_path):
    a, b = replicas
    pairs = exhaustive(names_of(feats))
    pairs_file = tmp_path / "pairs.txt"
    write_pairs(pairs_file, pairs)
    parts = []
    for i in range(3):
        part = str(tmp_path / f"part{i}.h5")
        assert main(["--features", feats, "--pairs", str(pairs_file), "--matches", part, "--shard", f"{i}/3",
                     "--server", (a if i % 2 else b).address, "--no-progress"]) == 0
        parts.append(part)
    merged = str(tmp_path / "merged.h5")
    assert main(["merge", merged, *parts]) == 0
    copied, dup = merge(merged, parts)  # merging again adds nothing
    assert copied == 0 and dup == len(pairs)
    with Client(a.address) as c:
        assert_matches_equal(merged, feats, c, pairs)


def test_bad_features_fail_the_pair_not_the_run(replicas, tmp_path):
    a, _ = replicas
    imgs = scene(images=3, seed=3)
    path = tmp_path / "f.h5"
    write_hloc_features(path, imgs)
    names = sorted(imgs)
    with h5py.File(path, "a") as fd:  # an image whose descriptors have the wrong dimension
        g = fd.create_group("broken.jpg")
        g.create_dataset("keypoints", data=np.zeros((5, 2), np.float32) + 10)
        g.create_dataset("descriptors", data=np.zeros((DIM + 3, 5), np.float32))
        g.create_dataset("image_size", data=np.array([W, H]))
        g = fd.create_group("empty.jpg")
        g.create_dataset("keypoints", data=np.zeros((0, 2), np.float32))
        g.create_dataset("descriptors", data=np.zeros((DIM, 0), np.float32))
        g.create_dataset("image_size", data=np.array([W, H]))
    pairs = [(names[0], names[1]), (names[0], "broken.jpg"), ("empty.jpg", names[2]), (names[1], names[2])]
    out = str(tmp_path / "m.h5")
    s = match_pairs(str(path), pairs, out, [a.address], progress=False)
    assert s.computed == 3 and len(s.failed) == 1 and s.failed[0][1] == "broken.jpg"
    assert "INVALID_ARGUMENT" in s.failed[0][2]
    m, _ = hloc_get_matches(out, "empty.jpg", names[2])
    assert m.shape == (0, 2)


def test_sigterm_writes_what_arrived_and_a_rerun_finishes(replicas, tmp_path):
    a, b = replicas
    imgs = scene(images=24, seed=5)
    feats = tmp_path / "f.h5"
    write_hloc_features(feats, imgs)
    pairs = exhaustive(sorted(imgs))  # 276 pairs
    pairs_file = tmp_path / "pairs.txt"
    write_pairs(pairs_file, pairs)
    out = tmp_path / "m.h5"
    cmd = [sys.executable, "-m", "makegnn_client.match_pairs", "--features", str(feats), "--pairs", str(pairs_file),
           "--matches", str(out), "--server", a.address, "--flush-every", "4", "--window", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.3)
        try:
            with h5py.File(out, "r") as fd:
                if sum(1 for k in fd for _ in fd[k]) >= 8:
                    break
        except (OSError, KeyError):
            pass
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "rerun the same command" in err
    with h5py.File(out, "r") as fd:
        done = sum(1 for k in fd for _ in fd[k])
    assert 8 <= done < len(pairs)
    rerun = subprocess.run(cmd[:-2] + ["--server", b.address], capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{len(pairs) - done} pairs written" in rerun.stderr and f"{done} already there" in rerun.stderr
    with Client(a.address) as c:
        assert_matches_equal(out, str(feats), c, pairs[::17])
