"""Regenerates subpix_opencv46.json: what OpenCV 4.6.0's own Python build returns on
singlemarkersoriginal.jpg with sub-pixel corner refinement (window 5, 30 iterations, 0.1 px).
A regression baseline for our parameter plumbing, not a published reference.
Run with opencv-contrib-python-headless==4.6.0.66 (and numpy<2)."""
import json
import cv2

img = cv2.imread("singlemarkersoriginal.jpg", cv2.IMREAD_GRAYSCALE)
params = cv2.aruco.DetectorParameters_create()
params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
params.cornerRefinementWinSize = 5
params.cornerRefinementMaxIterations = 30
params.cornerRefinementMinAccuracy = 0.1
corners, ids, _ = cv2.aruco.detectMarkers(img, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), parameters=params)
out = {
    "generator": f"opencv-contrib-python-headless {cv2.__version__}, make_subpix_reference.py",
    "markers": [{"id": int(i), "corners": [float(v) for v in c.reshape(-1)]} for i, c in zip(ids.ravel(), corners)],
}
json.dump(out, open("subpix_opencv46.json", "w"), indent=1)
