"""Training pairs from real photos by random homographies (docs/model.md "Training").

Every pair is a pure function of (photo list, pair index, seed, n, size): pair i is generated
from ``np.random.default_rng([seed, i])``, so a pair cache can be deleted and regenerated
bit-for-bit, and a resumed training run sees exactly the same data.

    # pre-generate a cache (shards of SHARD pairs) ahead of training (optional, train.py also
    # generates shards on the fly, interleaved with the steps):
    python train/data.py gen --out train/cache/pairs/n512_s0_p4_d2 --n 512 --photos v4 --shards 0:40

Per-sample keys are the model's (kpts0/1 (n,2) pixels, size0/1 (2,) = (W,H), desc0/1 (n,128)
RootSIFT, scores0/1 (n,) SIFT responses / max) plus gt_matches0 (n,) = index into image 1, -1
unmatched, -2 ignored, gt_matches1 likewise, and H (3,3) mapping image-0 pixels to image-1.
"""

from __future__ import annotations

import argparse
import functools
import glob
import multiprocessing
import os
import time

import cv2
import numpy as np

cv2.setNumThreads(1)

DATA_ROOT = os.environ.get("MAKEGNN_DATA", os.path.join(os.path.dirname(__file__), "..", "..",
                                                         "shared", "data"))
TRAIN_DIRS = ["opencv_samples", "lightglue_assets", "phototourism_sample"]
# Not photos (or not to be used): a disparity map.
TRAIN_EXCLUDE = {"opencv_samples/aloeGT.png", "opencv_samples/essential_mat_data.txt"}
# Held out for homography evaluation (eval.py); never trained on.
HOLDOUT = [
    "lightglue_assets/sacre_coeur2.jpg",
    "opencv_samples/leuvenB.jpg",
    "phototourism_sample/st_pauls_cathedral_30776973_2635313996.jpg",
    "phototourism_sample/united_states_capitol_26757027_6717084061.jpg",
]
# Real photographs shipped in scikit-image's wheel (skimage/data). Excluded on purpose:
# motorcycle_left/right (that is dev/motorcycle_stereo), synthetic or non-photo images
# (chessboard, color, logo, horse, phantom, clock_motion, blobs), microscopy/astro/medical
# images (cell, ihc, hubble_deep_field, retina, microaneurysms).
SKIMAGE_PHOTOS = ["astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png",
                  "coins.png", "grass.png", "gravel.png", "moon.png", "page.png", "rocket.jpg",
                  "text.png"]

# Photo set "v2" adds real photographs from Debian desktop-background packages (bookworm), fetched
# and downscaled into PHOTO_DIR by `data.py photos` (apt-get download + dpkg-deb -x; nothing is
# installed). Abstract, rendered and drawn backgrounds in those packages are left out by this list.
DEBIAN_PHOTOS = {
    "mate-backgrounds": [f"usr/share/backgrounds/mate/nature/{f}.jpg" for f in [
        "Aqua", "Blinds", "Dune", "FreshFlower", "Garden", "GreenMeadow", "LadyBird",
        "RainDrops", "Storm", "TwoWings", "Wood", "YellowFlower"]],
    "gnome-backgrounds": ["usr/share/backgrounds/gnome/wood-l.webp"],
    "lomiri-wallpapers-16.04": [f"usr/share/backgrounds/{f}.jpg" for f in [
        "Dragonfly_by_Bolly", "Picture_0B_by_freespace", "Picture_1A_by_freespace",
        "Wine_by_Jakkub_Mede", "aitzgorri_by_Aitzol_Berasategi", "friends_by_Aitzol_Berasategi",
        "life_by_Aitzol_Berasategi", "picosdeeuropa_by_Aitzol_Berasategi",
        "seeding_by_Clements_Engelhardt", "sunset_by_Aitzol_Berasategi"]],
    "lomiri-wallpapers-20.04": ["usr/share/backgrounds/Kleiber_by_Lukas_Baubkus.jpg"],
    "plasma-workspace-wallpapers": [f"usr/share/wallpapers/{f}/contents/images/2560x1600.jpg"
                                    for f in ["BytheWater", "ColorfulCups", "EveningGlow",
                                              "FallenLeaf", "Grey", "OneStandsOut", "Path"]],
}
# Photo set "v3" adds real photographs from nine more bookworm packages (surveyed
# for photos vs. art and for licences; train/README.md): GCompris' monument and world-music
# photos (inside Qt resource bundles: a member "X.rcc:/path" is the resource /path of the bundle
# X.rcc, read by ``rcc_read``), Tux Paint's photo templates, LXQt and Palapeli photos, and photos
# in the Qt, Kivy and scikit-learn example data. Left out on purpose: opencv-doc (it also ships
# the Oxford graffiti and Leuven images, one of them a held-out photo here), and photos with no
# per-file source or licence (tuxtype-data, digikam-data).
_GC_MONUMENTS = "usr/share/gcompris-qt/rcc/explore_monuments.rcc:" \
    "/gcompris/src/activities/explore_monuments/resource"
_GC_MUSIC = "usr/share/gcompris-qt/rcc/explore_world_music.rcc:" \
    "/gcompris/src/activities/explore_world_music/resource/music"
_QT5 = "usr/lib/x86_64-linux-gnu/qt5/examples"
DEBIAN_PHOTOS_V3 = {
    "gcompris-qt-data": [f"{_GC_MONUMENTS}/{d}/{f}.webp" for d, fs in [
        ("egypt", ["greatPyramidOfGiza"]),
        ("france", ["arlesAmphitheater", "chateaudeChambord", "chateaudeChenonceau",
                    "citedeCarcassonne", "eiffelTower", "montStMichel", "palaisdesPapes",
                    "pontduGard", "reimsCathedral", "rocamadour"]),
        ("germany", ["aulaPalatina", "berlinCathedral", "brandenburgGate",
                     "neuschwansteinCastle", "schwerinPalace", "trierImperialBaths",
                     "wormsCathedral"]),
        ("india", ["ajantaCave", "charminar", "gatewayofIndia", "goldenTemple", "greatStupa",
                   "hawaMahal", "konarkSunTemple", "mysorePalace", "qutubMinar", "rangGhar",
                   "victoriaMemorial"]),
        ("usa", ["canyondeChelly", "castillodeSanMarcos", "castleClinton", "fortSumter",
                 "georgeWashingtonBirthplace", "lincolnMemorial", "mountRushmore", "navajo",
                 "statueofLiberty"]),
        ("wonders", ["chichenItza", "christTheRedeemer", "colosseum", "greatWallofChina",
                     "machuPicchu", "petra", "tajMahal"]),
    ] for f in fs] + [f"{_GC_MUSIC}/{f}.webp" for f in [
        "africa", "america", "australia", "italy", "japan", "mexico", "orchestra"]],
    "tuxpaint-data": [f"usr/share/tuxpaint/templates/{f}.jpg" for f in [
        "burnt_bark", "cliff", "corn_maze", "lighthouse", "mossy_log", "mudstone", "ocean_splash",
        "ocean_waves", "redwoods_above", "rocks", "sheep", "wool_mill_machine", "trees_above",
        "trees_at_dusk"]],
    "lxqt-themes": [f"usr/share/lxqt/wallpapers/{f}" for f in [
        "flowers.png", "after-the-rain.jpg", "this-is-not-windows.jpg", "cloud.png",
        "butterfly.png"]],
    "palapeli-data": [f"usr/share/palapeli/collection/{f}.jpg" for f in [
        "castle-maintenon", "cincinnati-bridge", "citrus-fruits", "european-honey-bee",
        "panther-chameleon-female"]],
    "python-kivy-examples": ["usr/share/kivy-examples/demo/pictures/images/Wall.jpg",
                             "usr/share/kivy-examples/demo/pictures/images/faust_github.jpg",
                             "usr/share/kivy-examples/widgets/cityCC0.png"],
    "qtdeclarative5-examples": [f"{_QT5}/quick/customitems/scrollbar/pics/niagara_falls.jpg",
                                f"{_QT5}/quick/touchinteraction/flickable/content/cork.jpg"],
    "qtmultimedia5-examples": [f"{_QT5}/multimedia/video/qmlvideo/images/leaves.jpg"],
    "python3-sklearn": [f"usr/lib/python3/dist-packages/sklearn/datasets/images/{f}.jpg"
                        for f in ["china", "flower"]],
}


def _gcompris(bundle: str, folder: str, names: list[str], suffix: str = ".webp") -> list[str]:
    """Members of GCompris' resource bundle BUNDLE.rcc: /gcompris/src/activities/FOLDER/NAME +
    SUFFIX."""
    return [f"usr/share/gcompris-qt/rcc/{bundle}.rcc:/gcompris/src/activities/{folder}/{n}{suffix}"
            for n in names]


# Photo set "v4" adds 68 more real photographs from two of set v3's packages (the
# survey in train/README.md): GCompris' animal photos (erase, explore_farm_animals,
# explore_world_animals), its "details" landmark photos, underwater scenes (clickgame), two more
# pyramids and a music scene, and five Tux Paint photos. Weaker texture than set v3's on the whole
# (soft backgrounds); drawings, cut-outs, paintings and mostly flat or blurred photos are left out.
DEBIAN_PHOTOS_V4 = {
    "gcompris-qt-data":
        _gcompris("clickgame", "clickgame/resource", ["sea1", "sea2", "sea3", "sea4", "sea6"])
        + _gcompris("details", "details/resource/image", [
            "EgeskovSlotSpejling", "GizahPyramids", "EilanDonanCastle", "Chenonceau", "NDP",
            "Nagoya", "TajMahal", "Neuschwanstein", "OperaSidney"], "_background.webp")
        + _gcompris("erase", "erase/resource", [
            "gorilla", "pika", "calf", "penguin", "nubian_ibex", "camels", "macaque", "swans",
            "long_nosed_monkey", "chamaeleon", "flying_fox", "gibbon", "rhinoceros", "crab",
            "goat", "toucan", "gosling", "alpaca", "cheetah", "butterfly", "meerkats", "kitten",
            "red_panda", "squirrel", "spoonbills"])
        + _gcompris("explore_farm_animals", "explore_farm_animals/resource/animals",
                    ["dog", "cow", "chicken", "horse", "sheep", "pig"])
        + _gcompris("explore_monuments", "explore_monuments/resource/egypt",
                    ["meidumPyramid", "bentPyramid"])
        + _gcompris("explore_world_animals", "explore_world_animals/resource/animals", [
            "crocodile", "giraffe", "koala", "bison", "dragon", "jaguar", "hedgehog", "kangaroo",
            "narwhal", "moose", "panda", "chameleon", "lemur", "polar_bear", "scarlet_macaw"])
        + _gcompris("explore_world_music", "explore_world_music/resource/music", ["ireland"]),
    "tuxpaint-data": [f"usr/share/tuxpaint/templates/{f}.jpg" for f in [
        "mossy_bark", "spiders_web", "sun_behind_clouds", "sun_behind_leaves"]]
    + ["usr/share/tuxpaint/starters/reef-back.png"],
}
# The exact package versions set v2 was built from (bookworm), fetched pinned, and the
# sha256 of every listed member as packaged (train/photos_v2.sha256): a later fetch that would
# train on other pixels fails instead of silently changing the data.
DEBIAN_VERSIONS = {
    "mate-backgrounds": "1.26.0-1",
    "gnome-backgrounds": "43.1-1",
    "lomiri-wallpapers-16.04": "20.04.0-2",
    "lomiri-wallpapers-20.04": "20.04.0-2",
    "plasma-workspace-wallpapers": "4:5.27.5-2",
    # set v3, all from bookworm's release pool
    "gcompris-qt-data": "3.1-2",
    "tuxpaint-data": "1:0.9.28-sdl2-1",
    "lxqt-themes": "1.2.0-1",
    "palapeli-data": "4:22.12.3-1",
    "python-kivy-examples": "2.1.0-1",
    "qtdeclarative5-examples": "5.15.8+dfsg-3",
    "qtmultimedia5-examples": "5.15.8-2",
    "python3-sklearn": "1.2.1+dfsg-1",
}
# Twelve of set v3's photos are never trained on: they validate on photos the model has not
# seen (train.py / pick.py --val-photos unseen), as the held-out evaluation photos are unseen,
# where the default validation pairs are new warps of training photos.
VAL_UNSEEN = {
    "gcompris-qt-data": [f"{_GC_MONUMENTS}/{f}.webp" for f in [
        "france/reimsCathedral", "germany/berlinCathedral", "germany/wormsCathedral",
        "india/mysorePalace", "india/victoriaMemorial", "usa/castleClinton",
        "wonders/colosseum", "wonders/petra"]] + [f"{_GC_MUSIC}/orchestra.webp"],
    "tuxpaint-data": ["usr/share/tuxpaint/templates/wool_mill_machine.jpg"],
    "palapeli-data": ["usr/share/palapeli/collection/cincinnati-bridge.jpg"],
    "python-kivy-examples": ["usr/share/kivy-examples/demo/pictures/images/Wall.jpg"],
}
_HERE = os.path.dirname(os.path.abspath(__file__))
DEBIAN_SUMS = os.path.join(_HERE, "photos_v2.sha256")
# the Debian photos each set adds, and the file holding the sha256 of its members as packaged
DEBIAN_SETS = {"v2": (DEBIAN_PHOTOS, DEBIAN_SUMS),
               "v3": (DEBIAN_PHOTOS_V3, os.path.join(_HERE, "photos_v3.sha256")),
               "v4": (DEBIAN_PHOTOS_V4, os.path.join(_HERE, "photos_v4.sha256"))}
# Everything fetched or generated (photos, pair shards, evaluation sets) lives under one cache
# root, by default train/cache/ (ignored by git); MAKEGNN_CACHE moves it, MAKEGNN_PHOTOS moves
# the photos alone.
CACHE_DIR = os.environ.get("MAKEGNN_CACHE", os.path.join(_HERE, "cache"))
PAIRS_DIR = os.path.join(CACHE_DIR, "pairs")
PHOTO_DIR = os.environ.get("MAKEGNN_PHOTOS", os.path.join(CACHE_DIR, "photos"))
PHOTO_SETS = ("v1", "v2", "v3", "v4")
PHOTO_MAX_SIDE = 1600  # fetched photos are downscaled (INTER_AREA) so that the long side <= this

WIDTH, HEIGHT = 640, 480
SHARD = 16
MATCH_PX = 3.0
UNMATCHED_PX = 5.0
TIE_PX_PER_DESC = 1e-3
PAD_KSIZE = 4.0  # SIFT size given to a padding point (px); training cuts padding away
# Version of the training pairs: 2 = descriptor tie-break in the GT, clean photometric noise,
# real-point counts stored (training slices padding away). Part of a shard's meta, so a cache of
# another version is regenerated rather than mixed in.
DATA_VERSION = 2


def skimage_dir() -> str:
    import skimage

    return os.path.join(os.path.dirname(skimage.__file__), "data")


def debian_photo_name(pkg: str, member: str) -> str:
    """File name of a fetched Debian photo in PHOTO_DIR: package + the distinguishing path part
    (a KDE wallpaper's theme directory for .../THEME/contents/images/WxH.jpg, else the stem)."""
    parts = member.split("/")
    wallpaper = len(parts) >= 4 and parts[-3:-1] == ["contents", "images"]
    stem = parts[-4] if wallpaper else os.path.splitext(parts[-1])[0]
    return f"{pkg}__{stem}.png"


def debian_sets_of(photo_set: str) -> list[str]:
    """The DEBIAN_SETS a photo set includes: none for v1, v2 for v2, v2 and v3 for v3, v2-v4 for
    v4."""
    return [s for s in DEBIAN_SETS if PHOTO_SETS.index(s) <= PHOTO_SETS.index(photo_set)]


def debian_photos(photo_dir: str = PHOTO_DIR, photo_set: str = "v2",
                  exclude: dict[str, list[str]] | None = None) -> list[str]:
    """The fetched Debian photos set photo_set adds (v2's, v3's or v4's; "unseen": VAL_UNSEEN), in
    list order, less those listed in exclude."""
    members = VAL_UNSEEN if photo_set == "unseen" else DEBIAN_SETS[photo_set][0]
    skip = {(pkg, m) for pkg, ms in (exclude or {}).items() for m in ms}
    files = [os.path.join(photo_dir, debian_photo_name(pkg, m))
             for pkg, ms in members.items() for m in ms if (pkg, m) not in skip]
    missing = [f for f in files if not os.path.exists(f)]
    if missing:
        raise FileNotFoundError(f"{len(missing)} photos of set {photo_set} missing (first: "
                                f"{missing[0]}): run `python train/data.py photos --set "
                                f"{'v4' if photo_set == 'unseen' else photo_set} --out "
                                f"{photo_dir}`")
    return files


def rcc_read(path: str, inner: str) -> bytes:
    """The bytes of resource ``inner`` (e.g. "/gcompris/src/x.webp") in the Qt resource bundle
    ``path`` (rcc binary format versions 1-3: header "qres", version, then the offsets of the
    tree, data and names sections; a tree node is 14 bytes (v1) or 22 (v2+: a modification time
    follows); names are UTF-16BE with a length and a hash; a directory node holds its child
    count and first child index; a file node the offset of its data, a 4-byte length and the
    bytes, zlib-compressed behind a 4-byte size when flag 1 is set)."""
    import struct
    import zlib

    with open(path, "rb") as fh:
        b = fh.read()
    if b[:4] != b"qres":
        raise ValueError(f"{path} is not a Qt resource bundle")
    version, tree, data, names = struct.unpack(">IIII", b[4:20])
    node_size = 14 if version == 1 else 22

    def node(i: int) -> tuple[int, int, bytes]:
        o = tree + i * node_size
        name_off, flags = struct.unpack(">IH", b[o:o + 6])
        return name_off, flags, b[o + 6:o + 14]

    def name(off: int) -> str:
        length = struct.unpack(">H", b[names + off:names + off + 2])[0]
        return b[names + off + 6:names + off + 6 + 2 * length].decode("utf-16-be")

    i = 0
    for part in [p for p in inner.split("/") if p]:
        _, flags, rest = node(i)
        if not flags & 2:
            raise FileNotFoundError(f"{inner} in {path}: {part!r} is under a file")
        count, first = struct.unpack(">II", rest)
        i = next((c for c in range(first, first + count) if name(node(c)[0]) == part), -1)
        if i < 0:
            raise FileNotFoundError(f"{inner} in {path}")
    _, flags, rest = node(i)
    if flags & 2:
        raise IsADirectoryError(f"{inner} in {path}")
    if flags & 4:
        raise ValueError(f"{inner} in {path} is zstd-compressed (not supported)")
    off = data + struct.unpack(">I", rest[4:8])[0]
    size = struct.unpack(">I", b[off:off + 4])[0]
    blob = b[off + 4:off + 4 + size]
    return zlib.decompress(blob[4:]) if flags & 1 else blob


def read_member(root: str, member: str) -> bytes:
    """The bytes of a listed member of a package unpacked at root ("X.rcc:/path" reads a
    resource of a Qt bundle)."""
    if ".rcc:" in member:
        bundle, inner = member.split(".rcc:", 1)
        return rcc_read(os.path.join(root, bundle + ".rcc"), inner)
    with open(os.path.join(root, member), "rb") as fh:
        return fh.read()


def read_debian_sums(path: str = DEBIAN_SUMS) -> dict[str, str]:
    """`pkg/member` -> sha256 of the member as packaged (sha256sum format)."""
    sums = {}
    with open(path) as fh:
        for line in fh:
            if line.strip():
                digest, name = line.split(maxsplit=1)
                sums[name.strip()] = digest
    return sums


def fetch_debian_photos(out: str, photo_set: str = "v2", write_sums: bool = False) -> None:
    """The Debian photos of photo_set (v2: set v2's; v3: set v2's and v3's; v4: those of v2-v4):
    apt-get download each package at its DEBIAN_VERSIONS version, unpack it in a temporary
    directory, check every listed member against the set's sums file (or, with write_sums,
    write that file), write the photos downscaled to PHOTO_MAX_SIDE as PNG into out, with a
    manifest (sha256 of the PNG, package file, member)."""
    import hashlib
    import subprocess
    import tempfile

    sets = debian_sets_of(photo_set)
    os.makedirs(out, exist_ok=True)
    manifest = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in sets:
            members, sums_path = DEBIAN_SETS[name]
            writing = write_sums and name == photo_set  # earlier sets are always checked
            sums = {} if writing else read_debian_sums(sums_path)
            new_sums = []
            for pkg, listed in members.items():
                spec = f"{pkg}={DEBIAN_VERSIONS[pkg]}"
                got = subprocess.run(["apt-get", "download", spec], cwd=tmp,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                if got.returncode != 0:
                    raise RuntimeError(f"apt-get download {spec} failed (is that version still "
                                       f"in the archive?): {got.stderr.strip()}")
                deb = next(f for f in os.listdir(tmp)
                           if f.startswith(pkg + "_") and f.endswith(".deb"))
                root = os.path.join(tmp, pkg)
                subprocess.run(["dpkg-deb", "-x", os.path.join(tmp, deb), root], check=True)
                for m in listed:
                    try:
                        raw = read_member(root, m)
                    except FileNotFoundError as e:
                        raise FileNotFoundError(f"{m} in {deb}") from e
                    digest = hashlib.sha256(raw).hexdigest()
                    key = f"{pkg}/{m}"
                    if writing:
                        new_sums.append(f"{digest}  {key}")
                    elif sums.get(key) != digest:
                        raise RuntimeError(f"{key} in {deb}: sha256 {digest}, expected "
                                           f"{sums.get(key)} ({sums_path})")
                    im = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
                    if im is None:
                        raise ValueError(f"{m} in {deb} does not decode")
                    f = max(im.shape[:2]) / PHOTO_MAX_SIDE
                    if f > 1:
                        im = cv2.resize(im, (round(im.shape[1] / f), round(im.shape[0] / f)),
                                        interpolation=cv2.INTER_AREA)
                    dst = os.path.join(out, debian_photo_name(pkg, m))
                    cv2.imwrite(dst, im)
                    with open(dst, "rb") as fh:
                        digest = hashlib.sha256(fh.read()).hexdigest()
                    manifest.append(f"{digest}  {os.path.basename(dst)}  {deb}:{m}")
                os.remove(os.path.join(tmp, deb))
                subprocess.run(["rm", "-rf", root], check=True)
            if writing:
                with open(sums_path, "w") as fh:
                    fh.write("\n".join(new_sums) + "\n")
                print(f"wrote {sums_path}")
    with open(os.path.join(out, "MANIFEST"), "w") as fh:
        fh.write("\n".join(manifest) + "\n")
    print(f"{len(manifest)} photos in {out}")


def train_photos(root: str = DATA_ROOT, photo_set: str = "v1") -> list[str]:
    """v1: shared/data/train (minus HOLDOUT) + scikit-image photos (39); v2: v1 + DEBIAN_PHOTOS
    (70); v3: v2 + DEBIAN_PHOTOS_V3 less VAL_UNSEEN (142); v4: v3 + DEBIAN_PHOTOS_V4 (210)."""
    if photo_set not in PHOTO_SETS:
        raise ValueError(f"photo set {photo_set!r} is not one of {PHOTO_SETS}")
    files = []
    for d in TRAIN_DIRS:
        for f in sorted(glob.glob(os.path.join(root, "train", d, "*"))):
            rel = f"{d}/{os.path.basename(f)}"
            if rel in TRAIN_EXCLUDE or rel in HOLDOUT:
                continue
            if os.path.splitext(f)[1].lower() in (".jpg", ".jpeg", ".png"):
                files.append(f)
    files += [os.path.join(skimage_dir(), f) for f in SKIMAGE_PHOTOS]
    for name in debian_sets_of(photo_set):
        files += debian_photos(photo_set=name, exclude=VAL_UNSEEN)
    assert not any("/dev/" in f for f in files)
    return files


def val_photos(kind: str = "v1") -> list[str]:
    """Validation photos: "v1" (training photos of every set; new warps of them) or "unseen"
    (VAL_UNSEEN, never trained on)."""
    if kind == "unseen":
        return debian_photos(photo_set="unseen")
    if kind != "v1":
        raise ValueError(f"validation photos {kind!r} are not v1 or unseen")
    return train_photos(photo_set="v1")


def holdout_photos(root: str = DATA_ROOT) -> list[str]:
    return [os.path.join(root, "train", f) for f in HOLDOUT]


_IMG_CACHE: dict[str, np.ndarray] = {}


def load_photo(path: str) -> np.ndarray:
    """BGR uint8 (grey photos are replicated to 3 channels), cached in memory."""
    im = _IMG_CACHE.get(path)
    if im is None:
        im = cv2.imread(path, cv2.IMREAD_COLOR)
        if im is None:
            raise FileNotFoundError(path)
        _IMG_CACHE[path] = im
    return im


# ----------------------------------------------------------------------------- geometry

def warp_points(H: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply H to (n,2) points; returns (points, valid) with valid = positive depth."""
    ph = np.concatenate([p, np.ones((len(p), 1))], 1) @ H.T
    w = ph[:, 2]
    valid = w > 1e-8
    out = ph[:, :2] / np.where(valid, w, 1.0)[:, None]
    return out, valid


def sample_homography(rng: np.random.Generator, w: int, h: int, max_angle: float = 45.0,
                      scale: tuple[float, float] = (0.6, 1.6), persp: float = 0.15,
                      min_overlap: float = 0.35, tries: int = 50) -> np.ndarray:
    """H mapping image-0 pixels to image-1 pixels (both w x h): rotation, log-uniform scale,
    perspective corner jitter and translation, keeping >= min_overlap of each image visible in
    the other (checked on a grid)."""
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    c = np.array([w / 2, h / 2])
    gx, gy = np.meshgrid(np.linspace(0, w, 16), np.linspace(0, h, 12))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    best = None
    for _ in range(tries):
        a = np.deg2rad(rng.uniform(-max_angle, max_angle))
        s = np.exp(rng.uniform(np.log(scale[0]), np.log(scale[1])))
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * s
        # Corners of image 1's window, expressed in image 0.
        # image 1 shows content s times larger, rotated by a: its window in image 0 is 1/s.
        q = (corners - c) @ (R / (s * s)).T
        q = q + rng.uniform(-persp, persp, (4, 2)) * np.array([w, h]) / s
        t = rng.uniform(-0.3, 0.3, 2) * np.array([w, h])
        q = q + c + t
        H10 = cv2.getPerspectiveTransform(corners.astype(np.float32), q.astype(np.float32))
        H10 = H10.astype(np.float64)
        try:
            H01 = np.linalg.inv(H10)
        except np.linalg.LinAlgError:
            continue
        p10, v10 = warp_points(H10, grid)
        p01, v01 = warp_points(H01, grid)
        in0 = v10 & (p10[:, 0] >= 0) & (p10[:, 0] < w) & (p10[:, 1] >= 0) & (p10[:, 1] < h)
        in1 = v01 & (p01[:, 0] >= 0) & (p01[:, 0] < w) & (p01[:, 1] >= 0) & (p01[:, 1] < h)
        ov = min(in0.mean(), in1.mean())
        if v10.all() and ov >= min_overlap:
            return H01 / H01[2, 2]
        if v10.all() and (best is None or ov > best[0]):
            best = (ov, H01 / H01[2, 2])
    if best is None:
        return np.eye(3)
    return best[1]


def photo_to_view(rng: np.random.Generator, shape: tuple[int, int], w: int, h: int) -> np.ndarray:
    """Similarity mapping photo pixels to a random w x h crop of the photo (scaled to cover)."""
    ph, pw = shape
    s = max(w / pw, h / ph) * rng.uniform(1.0, 1.6)
    ox = rng.uniform(0, pw * s - w)
    oy = rng.uniform(0, ph * s - h)
    return np.array([[s, 0, -ox], [0, s, -oy], [0, 0, 1]], np.float64)


# ----------------------------------------------------------------------------- photometric

def photometric(rng: np.random.Generator, img: np.ndarray, clean: bool = False) -> np.ndarray:
    """Strong photometric augmentation of a BGR uint8 image; returns grey uint8.

    ``clean`` (training pairs, DATA_VERSION 2) halves the Gaussian noise (sigma 0.5-6 instead of
    1-12) and leaves out the salt-and-pepper speckle: both create extrema that repeat in neither
    view and take top-n keypoint slots. The random draws are the same either way, so a pair's
    geometry and other augmentations do not depend on ``clean``; eval.py's held-out warps keep
    the full-strength noise."""
    x = img.astype(np.float32) / 255.0
    # colour shift: per-channel gain and offset
    x = x * rng.uniform(0.8, 1.2, 3)[None, None] + rng.uniform(-0.05, 0.05, 3)[None, None]
    # brightness / contrast
    x = (x - 0.5) * rng.uniform(0.5, 1.5) + 0.5 + rng.uniform(-0.2, 0.2)
    x = np.clip(x, 0, 1)
    # gamma
    x = x ** np.exp(rng.uniform(np.log(0.5), np.log(2.0)))
    g = cv2.cvtColor((x * 255).astype(np.float32), cv2.COLOR_BGR2GRAY)
    r = rng.uniform()
    if r < 0.25:  # gaussian blur
        g = cv2.GaussianBlur(g, (0, 0), rng.uniform(0.5, 2.0))
    elif r < 0.45:  # motion blur
        k = int(rng.integers(3, 12))
        ker = np.zeros((k, k), np.float32)
        ker[k // 2] = 1.0
        M = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), rng.uniform(0, 180), 1.0)
        ker = cv2.warpAffine(ker, M, (k, k))
        ker /= max(ker.sum(), 1e-6)
        g = cv2.filter2D(g, -1, ker)
    if rng.uniform() < 0.7:  # gaussian noise
        sigma = rng.uniform(1, 12) * (0.5 if clean else 1.0)
        g = g + rng.normal(0, sigma, g.shape).astype(np.float32)
    if rng.uniform() < 0.2:  # salt and pepper / speckle
        m = rng.uniform(size=g.shape) < rng.uniform(0.001, 0.01)
        vals = rng.choice([0.0, 255.0], size=int(m.sum()))
        if not clean:
            g[m] = vals
    g = np.clip(g, 0, 255).astype(np.uint8)
    if rng.uniform() < 0.5:  # real JPEG artefacts
        q = int(rng.integers(15, 90))
        ok, buf = cv2.imencode(".jpg", g, [cv2.IMWRITE_JPEG_QUALITY, q])
        g = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return g


# ----------------------------------------------------------------------------- features

_SIFT = None


def rootsift(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    d /= np.maximum(d.sum(1, keepdims=True), 1e-12)
    return np.sqrt(d)


def extract(gray: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV SIFT -> RootSIFT, top n by response. Returns kpts (m,2), desc (m,128), resp (m,)."""
    return extract_full(gray, n)[:3]


def extract_full(gray: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
    """``extract`` plus each keypoint's SIFT size (diameter, px) and orientation (radians, from
    OpenCV's degrees): kpts, desc, resp, ksize (m,), kori (m,)."""
    global _SIFT
    if _SIFT is None:
        _SIFT = cv2.SIFT_create(contrastThreshold=0.02)
    kps, desc = _SIFT.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        z = np.zeros(0, np.float32)
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), z, z, z
    resp = np.array([k.response for k in kps], np.float32)
    order = np.argsort(-resp, kind="stable")[:n]
    pts = np.array([k.pt for k in kps], np.float32)[order]
    ksize = np.array([k.size for k in kps], np.float32)[order]
    kori = np.deg2rad(np.array([k.angle for k in kps], np.float64))[order].astype(np.float32)
    return pts, rootsift(desc[order]), resp[order], ksize, kori


def random_rootsift(rng: np.random.Generator, m: int) -> np.ndarray:
    d = np.abs(rng.normal(size=(m, 128))) ** 2 * (rng.uniform(size=(m, 128)) < 0.6)
    d[:, 0] += 1e-3
    return rootsift(d)


def ground_truth(k0: np.ndarray, k1: np.ndarray, H: np.ndarray, size1: tuple[int, int],
                 size0: tuple[int, int], real0: np.ndarray, real1: np.ndarray,
                 match_px: float = MATCH_PX, unmatched_px: float = UNMATCHED_PX,
                 desc0: np.ndarray | None = None, desc1: np.ndarray | None = None):
    """GT by reprojection: mutual NN with symmetric error < match_px -> match; nearest > unmatched_px
    or projected outside the other image -> -1; else -2 (ignored). Padding rows are -1 and are
    never candidates.

    With descriptors, ties in reprojection error are broken by descriptor distance (added as
    TIE_PX_PER_DESC px per unit of L2 distance, at most ~2e-3 px): OpenCV emits orientation twins,
    keypoints at the same position with equal response and different descriptors, and an index
    tie-break pairs the wrong twins whenever the warp's rotation reorders their angles."""
    n0, n1 = len(k0), len(k1)
    gt0 = np.full(n0, -1, np.int64)
    gt1 = np.full(n1, -1, np.int64)
    i0 = np.nonzero(real0)[0]
    i1 = np.nonzero(real1)[0]
    if len(i0) == 0 or len(i1) == 0:
        return gt0, gt1
    a, b = k0[i0].astype(np.float64), k1[i1].astype(np.float64)
    a1, va = warp_points(H, a)
    b0, vb = warp_points(np.linalg.inv(H), b)
    d01 = np.linalg.norm(a1[:, None] - b[None], axis=2)
    d10 = np.linalg.norm(a[:, None] - b0[None], axis=2)
    e = np.maximum(d01, d10)
    if desc0 is not None and desc1 is not None:
        da = desc0[i0].astype(np.float64)
        db = desc1[i1].astype(np.float64)
        dd = np.sqrt(np.maximum((da * da).sum(1)[:, None] + (db * db).sum(1)[None]
                                - 2 * da @ db.T, 0))
        e = e + TIE_PX_PER_DESC * dd
    e[~va] = np.inf
    e[:, ~vb] = np.inf
    nn0 = e.argmin(1)
    nn1 = e.argmin(0)
    min0 = e[np.arange(len(i0)), nn0]
    min1 = e[nn1, np.arange(len(i1))]
    w1, h1 = size1
    w0, h0 = size0
    out0 = ~va | (a1[:, 0] < 0) | (a1[:, 0] >= w1) | (a1[:, 1] < 0) | (a1[:, 1] >= h1)
    out1 = ~vb | (b0[:, 0] < 0) | (b0[:, 0] >= w0) | (b0[:, 1] < 0) | (b0[:, 1] >= h0)
    g0 = np.where((min0 > unmatched_px) | out0, -1, -2)
    g1 = np.where((min1 > unmatched_px) | out1, -1, -2)
    mutual = nn1[nn0] == np.arange(len(i0))
    ok = mutual & (min0 < match_px)
    g0[ok] = i1[nn0[ok]]
    g1[nn0[ok]] = i0[ok]
    gt0[i0] = g0
    gt1[i1] = g1
    return gt0, gt1


def relabel(pair: dict, unmatched_px: float) -> dict:
    """A cached pair with its ignored points (-2: nearest reprojection between MATCH_PX and
    UNMATCHED_PX, or a near one that is not mutual) re-cut at ``unmatched_px``: an ignored
    point whose nearest reprojection error exceeds it becomes unmatched (-1). At
    ``unmatched_px = MATCH_PX`` only the non-mutual near points stay ignored, and the matching
    loss pushes the 3-5 px near misses, which evaluation counts as wrong, to the dustbin.
    Matches are unchanged."""
    if unmatched_px >= UNMATCHED_PX:
        return pair
    m = int(pair.get("nreal0", len(pair["kpts0"])))
    n = int(pair.get("nreal1", len(pair["kpts1"])))
    real0 = np.arange(len(pair["kpts0"])) < m
    real1 = np.arange(len(pair["kpts1"])) < n
    size = (WIDTH, HEIGHT)
    g0, g1 = ground_truth(pair["kpts0"], pair["kpts1"], np.asarray(pair["H"], np.float64), size,
                          size, real0, real1, unmatched_px=unmatched_px,
                          desc0=np.asarray(pair["desc0"], np.float32),
                          desc1=np.asarray(pair["desc1"], np.float32))
    out = dict(pair)
    for key, g in (("gt_matches0", g0), ("gt_matches1", g1)):
        old = np.asarray(pair[key])
        out[key] = np.where((old == -2) & (g == -1), -1, old).astype(old.dtype)
    return out


def features_padded(rng, gray, n, pad: bool):
    """SIFT features of an image (``extract_full``), padded to n rows with random points when
    ``pad``: kpts, desc, scores, real, ksize, kori. The padding's size and orientation are
    constants (PAD_KSIZE, 0), so they draw nothing from ``rng``: the pairs' other draws are
    those they had before sizes and orientations were kept."""
    h, w = gray.shape
    k, d, r, z, o = extract_full(gray, n)
    s = r / max(float(r.max()), 1e-12) if len(r) else r
    real = np.ones(len(k), bool)
    if pad and len(k) < n:
        m = n - len(k)
        k = np.concatenate([k, (rng.uniform(size=(m, 2)) * [w - 1, h - 1]).astype(np.float32)])
        d = np.concatenate([d, random_rootsift(rng, m)])
        s = np.concatenate([s, rng.uniform(0, 0.2, m).astype(np.float32)])
        real = np.concatenate([real, np.zeros(m, bool)])
        z = np.concatenate([z, np.full(m, PAD_KSIZE, np.float32)])
        o = np.concatenate([o, np.zeros(m, np.float32)])
    return (k.astype(np.float32), d.astype(np.float32), s.astype(np.float32), real,
            z.astype(np.float32), o.astype(np.float32))


def make_pair(photos: list[str], index: int, seed: int, n: int, w: int = WIDTH, h: int = HEIGHT,
              pad: bool = True, clean: bool = True, full_noise: float = 0.0) -> dict:
    """Pair ``index`` of data seed ``seed``: a random view of a photo and a random homography of
    it, augmented (``photometric``; ``clean`` for training pairs), SIFT -> RootSIFT top n per
    image, GT by reprojection. ``pad`` appends random points up to n (shards need a fixed n);
    nreal0/1 say how many rows are real, and training uses only those. ``full_noise`` is the
    share of pairs that get the full-strength noise even when ``clean``, drawn per pair from a
    generator of its own, so the pair's other draws are those of the clean pair."""
    if clean and full_noise > 0:
        clean = bool(np.random.default_rng([seed, index, 1]).uniform() >= full_noise)
    rng = np.random.default_rng([seed, index])
    photo = photos[int(rng.integers(len(photos)))]
    img = load_photo(photo)
    A = photo_to_view(rng, img.shape[:2], w, h)
    H = sample_homography(rng, w, h)
    im0 = cv2.warpPerspective(img, A, (w, h), flags=cv2.INTER_LINEAR)
    im1 = cv2.warpPerspective(img, H @ A, (w, h), flags=cv2.INTER_LINEAR)
    if rng.uniform() < 0.5:  # swap the roles so both directions of the warp are seen
        im0, im1, H = im1, im0, np.linalg.inv(H)
        H = H / H[2, 2]
    g0 = photometric(rng, im0, clean)
    g1 = photometric(rng, im1, clean)
    k0, d0, s0, r0, z0, o0 = features_padded(rng, g0, n, pad)
    k1, d1, s1, r1, z1, o1 = features_padded(rng, g1, n, pad)
    gt0, gt1 = ground_truth(k0, k1, H, (w, h), (w, h), r0, r1, desc0=d0, desc1=d1)
    size = np.array([w, h], np.float32)
    return {"kpts0": k0, "kpts1": k1, "size0": size, "size1": size.copy(), "desc0": d0,
            "desc1": d1, "scores0": s0, "scores1": s1, "gt_matches0": gt0, "gt_matches1": gt1,
            "H": H.astype(np.float64), "photo": os.path.basename(photo), "img0": g0, "img1": g1,
            "nreal0": np.int64(r0.sum()), "nreal1": np.int64(r1.sum()), "kscale0": z0,
            "kscale1": z1, "kori0": o0, "kori1": o1}


# ----------------------------------------------------------------------------- shard cache

ARRAY_KEYS = ["kpts0", "kpts1", "desc0", "desc1", "scores0", "scores1", "gt_matches0",
              "gt_matches1", "H", "nreal0", "nreal1", "kscale0", "kscale1", "kori0", "kori1"]
# keys a shard written before SIFT sizes and orientations were kept lacks; it still loads
OPTIONAL_KEYS = {"kscale0", "kscale1", "kori0", "kori1"}
# per-point arrays of image 0 and image 1 (padding is appended after the real rows)
POINT_KEYS = (["kpts0", "desc0", "scores0", "gt_matches0", "kscale0", "kori0"],
              ["kpts1", "desc1", "scores1", "gt_matches1", "kscale1", "kori1"])


VAL_SEED_OFFSET = 1_000_003  # train.py --seed S validates on pairs of data seed S + this


def val_cache(n: int, val_seed: int, kind: str = "v1") -> str:
    """Shard dir of validation pairs (photo set v1, or VAL_UNSEEN's photos), named after the
    training seed they belong to: seed 1's (val seed 1000004) at n = 512 are
    PAIRS_DIR/n512_s1_val (n512_s1_val_unseen)."""
    return f"{PAIRS_DIR}/n{n}_s{val_seed - VAL_SEED_OFFSET}_val" + (
        "_unseen" if kind == "unseen" else "")


def train_cache(n: int, seed: int, photo_set: str, full_noise: float = 0.0) -> str:
    """Shard dir of training pairs (train.py's default --cache); a share of full-strength noise
    (``make_pair``'s ``full_noise``) adds its per-mille: ..._d2_f500 for half."""
    return f"{PAIRS_DIR}/n{n}_s{seed}_p{photo_set[1:]}_d{DATA_VERSION}" + (
        f"_f{noise_permille(full_noise)}" if full_noise else "")


def noise_permille(full_noise: float) -> int:
    if not 0.0 <= full_noise <= 1.0:
        raise ValueError(f"the full-noise share must lie in [0, 1], not {full_noise}")
    return int(round(full_noise * 1000))


def noise_share(text: str) -> float:
    """argparse type of ``--full-noise``: a share in [0, 1], refused at parse time rather than
    in a shard writer."""
    try:
        p = float(text)
        noise_permille(p)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return p


def shard_meta(seed: int, n: int, full_noise: float = 0.0) -> list[int]:
    """A shard's meta row: seed, n, pairs per shard, DATA_VERSION, and the full-noise share in
    per-mille when it is not zero (clean shards keep the four fields they always had)."""
    return [seed, n, SHARD, DATA_VERSION] + ([noise_permille(full_noise)] if full_noise else [])


def shard_path(cache: str, s: int) -> str:
    return os.path.join(cache, f"shard_{s:05d}.npz")


def write_shard(cache: str, s: int, photos: list[str], seed: int, n: int,
                full_noise: float = 0.0) -> str:
    os.makedirs(cache, exist_ok=True)
    pairs = [make_pair(photos, s * SHARD + j, seed, n, full_noise=full_noise)
             for j in range(SHARD)]
    arr = {}
    for k in ARRAY_KEYS:
        v = np.stack([p[k] for p in pairs])
        if k.startswith("desc"):
            v = v.astype(np.float16)  # RootSIFT values in [0,1]; halves the cache
        elif k.startswith("gt"):
            v = v.astype(np.int16)
        arr[k] = v
    arr["size"] = np.array([WIDTH, HEIGHT], np.float32)
    arr["meta"] = np.array(shard_meta(seed, n, full_noise), np.int64)
    path = shard_path(cache, s)
    tmp = f"{path}.{os.getpid()}.tmp.npz"  # per process: two runs may share a cache
    np.savez(tmp, **arr)
    os.replace(tmp, path)
    return path


def shard_ready(cache: str, s: int, seed: int, n: int, full_noise: float = 0.0) -> bool:
    """Whether shard s exists, was made with these parameters and reads (a shard another process
    is renaming into place, or a damaged one, is not ready)."""
    path = shard_path(cache, s)
    if not os.path.exists(path):
        return False
    try:
        with np.load(path) as z:
            return list(z["meta"]) == shard_meta(seed, n, full_noise)
    except (OSError, ValueError, KeyError):
        return False


def load_shard(cache: str, s: int, seed: int, n: int, photos: list[str] | None = None,
               full_noise: float = 0.0) -> dict:
    """Load shard s, generating it first when missing or made with other parameters."""
    path = shard_path(cache, s)
    if shard_ready(cache, s, seed, n, full_noise):
        z = np.load(path)
        return {k: z[k] for k in z.files}
    write_shard(cache, s, photos if photos is not None else train_photos(), seed, n, full_noise)
    z = np.load(path)
    return {k: z[k] for k in z.files}


def ensure_shard(cache: str, s: int, photos: list[str], seed: int, n: int,
                 full_noise: float = 0.0) -> bool:
    """``write_shard`` unless shard s is already there with these parameters (``data.py gen``
    over a range part of which exists makes only the rest); whether it wrote the shard."""
    if shard_ready(cache, s, seed, n, full_noise):
        return False
    write_shard(cache, s, photos, seed, n, full_noise)
    return True


def shard_pairs(shard: dict, unmatched_px: float = UNMATCHED_PX) -> list[dict]:
    """The pairs of a loaded shard, one dict each, their labels re-cut at ``unmatched_px``
    (``relabel``)."""
    keys = [k for k in ARRAY_KEYS if k in shard or k not in OPTIONAL_KEYS]
    return [relabel({k: shard[k][j] for k in keys}, unmatched_px) for j in range(SHARD)]


def load_pairs(cache: str, seed: int, n: int, count: int, photos: list[str],
               unmatched_px: float = UNMATCHED_PX) -> list[dict]:
    """The first ``count`` pairs of a shard cache (shards generated when missing), one dict each,
    labelled as ``shard_pairs`` does."""
    out: list[dict] = []
    for s in range((count + SHARD - 1) // SHARD):
        out += shard_pairs(load_shard(cache, s, seed, n, photos), unmatched_px)
    return out[:count]


def stats(p: dict) -> dict:
    g = p["gt_matches0"]
    return {"matches": int((g >= 0).sum()), "unmatched": int((g == -1).sum()),
            "ignored": int((g == -2).sum())}


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("gen", help="generate shards start:end into --out (those already there with these parameters are kept)")
    g.add_argument("--out", required=True)
    g.add_argument("--n", type=int, default=512)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--shards", default="0:8")
    g.add_argument("--jobs", type=int, default=1, help="processes, one shard each at a time")
    g.add_argument("--photos", choices=PHOTO_SETS, default="v1", help="training photo set")
    g.add_argument("--full-noise", type=noise_share, default=0.0, metavar="P",
                   help="share of pairs with the full-strength photometric noise (make_pair)")
    f = sub.add_parser("photos", help="fetch the Debian photos of a set (apt-get download)")
    f.add_argument("--out", default=PHOTO_DIR)
    f.add_argument("--set", default="v2", choices=list(DEBIAN_SETS),
                   help="v2: set v2's photos; v3: set v2's and v3's; v4: v2's, v3's and v4's")
    f.add_argument("--write-sums", action="store_true",
                   help="write --set's photos_vN.sha256 instead of checking against it (the "
                   "sets before it are still checked)")
    v = sub.add_parser("show", help="draw a few pairs with GT matches to a PNG")
    v.add_argument("--out", default="/tmp/pairs.png")
    v.add_argument("--n", type=int, default=512)
    v.add_argument("--count", type=int, default=4)
    args = ap.parse_args()
    if args.cmd == "photos":
        fetch_debian_photos(args.out, args.set, args.write_sums)
        return
    photos = train_photos(photo_set=getattr(args, "photos", "v1"))
    if args.cmd == "gen":
        a, b = (int(x) for x in args.shards.split(":"))
        t = time.time()
        job = functools.partial(ensure_shard, args.out, photos=photos, seed=args.seed,
                                n=args.n, full_noise=args.full_noise)
        with multiprocessing.Pool(args.jobs) as pool:  # forked: cv2 stays at one thread
            # in order, so shards become available to a training run from the front
            made = 0
            for s, wrote in zip(range(a, b), pool.imap(job, range(a, b))):
                if not wrote:
                    print(f"shard {s}: kept", flush=True)
                    continue
                made += 1
                print(f"shard {s}: {made * SHARD / (time.time() - t):.2f} pairs/s", flush=True)
    else:
        rows = []
        for i in range(args.count):
            t = time.time()
            p = make_pair(photos, i, 1234, args.n)
            print(p["photo"], stats(p), f"{time.time() - t:.3f}s")
            rows.append(draw_pair(p))
        cv2.imwrite(args.out, np.concatenate(rows, 0))


def draw_pair(p: dict, w: int = WIDTH, h: int = HEIGHT) -> np.ndarray:
    canvas = cv2.cvtColor(np.concatenate([p["img0"], p["img1"]], 1), cv2.COLOR_GRAY2BGR)
    for i, (k, g) in enumerate([(p["kpts0"], p["gt_matches0"]), (p["kpts1"], p["gt_matches1"])]):
        for (x, y), m in zip(k, g):
            col = (0, 255, 0) if m >= 0 else ((0, 0, 255) if m == -1 else (255, 0, 0))
            cv2.circle(canvas, (int(x) + i * w, int(y)), 2, col, -1)
    for i, j in enumerate(p["gt_matches0"]):
        if j >= 0 and i % 8 == 0:
            a, b = p["kpts0"][i], p["kpts1"][j]
            cv2.line(canvas, (int(a[0]), int(a[1])), (int(b[0]) + w, int(b[1])), (0, 255, 255), 1)
    return canvas


if __name__ == "__main__":
    main()
