#!/usr/bin/env python3
"""Make the two bundled demo images from scikit-image's `coffee` photo.

coffee.png ships inside the scikit-image package (skimage/data/coffee.png): "No copyright
restrictions. CC0 by the photographer (Rachel Michetti)", courtesy of Pikolo Espresso Bar
(scikit-image's skimage.data.coffee docstring). Our derived images are CC0 as well.

    python make_images.py [path/to/coffee.png]    # default: from an installed scikit-image

Writes coffee.jpg (the photo) and coffee_warped.jpg (a known homography of it: rotated by
about 15 degrees, zoomed in, with some perspective, cropped, darker and slightly blurred) beside this script.
The homography (image0 -> image1 pixels) is written to coffee_homography.txt.
"""
import pathlib
import sys

import cv2
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent


def source(argv):
    if len(argv) > 1:
        return cv2.imread(argv[1], cv2.IMREAD_COLOR)
    import skimage.data  # type: ignore[import-not-found]

    return cv2.cvtColor(skimage.data.coffee(), cv2.COLOR_RGB2BGR)


def main(argv):
    img = source(argv)
    assert img is not None and img.shape[:2] == (400, 600), "expected scikit-image's 600 x 400 coffee.png"
    h, w = img.shape[:2]
    rot = cv2.getRotationMatrix2D((w / 2, h / 2), 15.0, 1.1)
    H = np.vstack([rot, [0, 0, 1]])
    persp = np.array([[1.0, 0.05, 0.0], [0.02, 1.0, 0.0], [1.5e-4, -1e-4, 1.0]])
    H = persp @ H
    # re-centre: the middle of the photo stays in the middle of the frame (the rest is cropped)
    c = cv2.perspectiveTransform(np.array([[[w / 2, h / 2]]], np.float32), H)[0, 0]
    H = np.array([[1, 0, w / 2 - c[0]], [0, 1, h / 2 - c[1]], [0, 0, 1]]) @ H
    warped = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=(40, 40, 40))
    warped = cv2.GaussianBlur(cv2.convertScaleAbs(warped, alpha=0.85, beta=12), (3, 3), 0.6)
    cv2.imwrite(str(HERE / "coffee.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    cv2.imwrite(str(HERE / "coffee_warped.jpg"), warped, [cv2.IMWRITE_JPEG_QUALITY, 92])
    np.savetxt(HERE / "coffee_homography.txt", H / H[2, 2], fmt="%.9g")
    print("wrote", HERE / "coffee.jpg", HERE / "coffee_warped.jpg", HERE / "coffee_homography.txt")


if __name__ == "__main__":
    main(sys.argv)
