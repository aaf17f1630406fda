"""Regenerates corners_opencv46.json: the sub-pixel chessboard corners of the 13 views by the
recipe of reference.json (OpenCV's calibration sample), computed with the OpenCV build that
reproduces left_intrinsics.yml to 4e-13: opencv-contrib-python-headless==4.6.0.66 (numpy<2).
Debian 12's libopencv-dev 4.6.0 finds the same boards but its cornerSubPix lands up to
0.008 px away (left12.jpg), enough to move the calibration by more than 1e-6."""
import json

import cv2

ref = json.load(open("reference.json"))
views = []
for name in ref["images"]:
    gray = cv2.imread(name, cv2.IMREAD_GRAYSCALE)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_FAST_CHECK | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, (9, 6), flags)
    assert found, name
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1))
    views.append({"image": name, "corners": [[float(x), float(y)] for x, y in corners.reshape(-1, 2)]})
json.dump(
    {"generator": f"opencv-contrib-python-headless {cv2.__version__}, make_corners_reference.py", "board": [9, 6], "image_size": [640, 480], "views": views},
    open("corners_opencv46.json", "w"),
)
