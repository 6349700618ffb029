"""makegnn-reconstruct against a real server with the shipped weights: rendered views of a
textured box on a textured floor (the demo photo as texture) must come back as one COLMAP model
with every view registered, and the database must hold exactly the service's matches."""
import pathlib

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")
pycolmap = pytest.importorskip("pycolmap")
h5py = pytest.importorskip("h5py")

from conftest import REPO, Server  # noqa: E402
from makegnn_client import localize  # noqa: E402
from makegnn_client.reconstruct import main, read_matches, rootsift  # noqa: E402

SHIPPED = REPO / "weights" / "makegnn_rootsift.safetensors"
TEXTURE = REPO / "clients" / "python" / "demo" / "coffee.jpg"
W, H, F = 640, 480, 520.0


def look_at(c, target=(0.0, 0.0, 0.0)):
    """World-to-camera rotation of a camera at c looking at target (y down in the image)."""
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def render_views(n=6):
    """n views on an arc around a unit box standing on a floor, each face textured with a crop
    of the photo (planar faces: every face is a homography of its texture)."""
    tex = cv2.imread(str(TEXTURE))
    th, tw = tex.shape[:2]
    crops = [tex[: th // 2, : tw // 2], tex[: th // 2, tw // 2 :], tex[th // 2 :, : tw // 2], tex[th // 2 :, tw // 2 :],
             cv2.rotate(tex, cv2.ROTATE_90_CLOCKWISE)]
    b = 1.0
    faces = [  # (corners in world, outward normal, texture)
        (np.array([[-b, -b, -b], [b, -b, -b], [b, b, -b], [-b, b, -b]]), [0, 0, -1], crops[0]),
        (np.array([[b, -b, -b], [b, -b, b], [b, b, b], [b, b, -b]]), [1, 0, 0], crops[1]),
        (np.array([[-b, -b, b], [-b, -b, -b], [-b, b, -b], [-b, b, b]]), [-1, 0, 0], crops[2]),
        (np.array([[-b, -b, b], [b, -b, b], [b, -b, -b], [-b, -b, -b]]), [0, -1, 0], crops[3]),  # top (y up is -y)
        (np.array([[-4, b, -4], [4, b, -4], [4, b, 4], [-4, b, 4]]), [0, -1, 0], crops[4]),  # the floor
    ]
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    views = []
    for j in range(n):
        yaw = np.deg2rad(-30 + 60 * j / (n - 1))
        c = np.array([6 * np.sin(yaw), -2.2, -6 * np.cos(yaw)])
        R = look_at(c)
        img = np.full((H, W, 3), 90, np.uint8)
        for corners, normal, t in sorted(faces, key=lambda f: -np.linalg.norm(f[0].mean(0) - c)):
            if np.dot(normal, c - corners.mean(0)) <= 0:
                continue  # back face
            cam = (corners - c) @ R.T
            if (cam[:, 2] <= 0.1).any():
                continue
            px = (cam @ K.T)[:, :2] / cam[:, 2:]
            h, w = t.shape[:2]
            src = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
            Hm = cv2.getPerspectiveTransform(src, px.astype(np.float32))
            warped = cv2.warpPerspective(t, Hm, (W, H), flags=cv2.INTER_LINEAR)
            mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), Hm, (W, H)) > 127
            img[mask] = warped[mask]
        views.append(img)
    return views


@pytest.fixture(scope="module")
def shipped_server():
    if not SHIPPED.is_file():
        pytest.skip("weights/makegnn_rootsift.safetensors is absent")
    s = Server("--workers", "1", "--threads-per-worker", "1", weights=SHIPPED)
    yield s
    s.stop()


def test_rootsift_is_unit_norm_and_sorted():
    img = cv2.imread(str(TEXTURE), cv2.IMREAD_GRAYSCALE)
    k, d, s, sizes, oris = rootsift(img, 300)
    assert k.shape == (300, 2) and d.shape == (300, 128)
    assert sizes.shape == oris.shape == (300,) and (sizes > 0).all()
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-4) and (d >= 0).all()
    assert (np.diff(s) <= 0).all()


@pytest.fixture(scope="module")
def box_model(shipped_server, tmp_path_factory):
    """(images folder, makegnn-reconstruct output folder, what it printed)."""
    root = tmp_path_factory.mktemp("box")
    images = root / "images"
    images.mkdir()
    for j, v in enumerate(render_views()):
        cv2.imwrite(str(images / f"view{j}.png"), v)
    out = root / "out"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main([str(images), str(out), "--server", shipped_server.address, "--num-keypoints", "1024", "--no-progress"])
    assert rc == 0, buf.getvalue()
    return images, out, buf.getvalue()


def test_rendered_box_reconstructs(shipped_server, box_model):
    images, out, printed = box_model
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == 6, printed
    assert rec.num_points3D() > 150, printed
    assert rec.compute_mean_reprojection_error() < 1.5
    assert "| makegnn | 6 / 6 |" in printed
    # The database holds the service's matches, COLMAP's pixel convention on the keypoints.
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        ids = {img.name: img.image_id for img in db.read_all_images()}
        with h5py.File(out / "features.h5", "r") as ff, h5py.File(out / "matches.h5", "r") as fm:
            for a, b in [("view0.png", "view1.png"), ("view2.png", "view5.png")]:
                m = read_matches(fm, a, b)
                assert np.array_equal(db.read_matches(ids[a], ids[b]), m)
                assert np.allclose(db.read_keypoints(ids[a])[:, :2], ff[a]["keypoints"][()] + 0.5)
        assert db.num_verified_image_pairs() >= 10
    finally:
        db.close()


def test_every_view_localizes_against_the_others(shipped_server, box_model, tmp_path, capsys):
    _, out, _ = box_model
    report = tmp_path / "loo.json"
    rc = localize.main([str(out), "--leave-one-out", "--server", shipped_server.address, "--top", "5",
                        "--json", str(report)])
    assert rc == 0
    import json

    got = json.loads(report.read_text())
    assert got["summary"]["localized"] == 6
    assert got["summary"]["within_1deg_1pct"] == 6, got
    for q in got["queries"]:
        assert q["references"] == 5 and q["inliers"] >= 20


def test_query_image_pose_matches_its_model_pose(shipped_server, box_model, capsys):
    images, out, _ = box_model
    rc = localize.main([str(out), str(images / "view3.png"), "--server", shipped_server.address,
                        "--references", "view2.png", "view4.png", "--num-keypoints", "1024"])
    assert rc == 0
    import json

    pose = json.loads(capsys.readouterr().out)
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    true = rec.find_image_with_name("view3.png").cam_from_world()
    est = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array(pose["rotation_xyzw"])), np.array(pose["translation"]))
    rot, _ = localize.pose_errors(est, true)
    assert pose["inliers"] >= 30 and rot < 1.0


def test_too_few_images_is_a_clear_error(shipped_server, tmp_path):
    (tmp_path / "one").mkdir()
    cv2.imwrite(str(tmp_path / "one" / "a.png"), np.zeros((20, 20), np.uint8))
    with pytest.raises(SystemExit, match="at least 2"):
        main([str(tmp_path / "one"), str(tmp_path / "out"), "--server", shipped_server.address])


def test_textures_exist():
    assert pathlib.Path(TEXTURE).is_file()
