#!/usr/bin/env python3
"""The paper's method (Li et al. 2026) in Python with OpenCV, the paper's stack, as a reference
for sgloc's implementation of it.

It reads a dataset written by `sgloc sim --out DIR` (frames, gait events, calibration views,
scenario) and, like the paper:
  1. calibrates the camera (Zhang, cv2.calibrateCamera) on the dataset's chessboard views,
  2. detects the ArUco markers with sub-pixel corners (cv2.aruco, CORNER_REFINE_SUBPIX),
  3. solves the initial extrinsics from the operator's install entry (the scenario's [install]
     tubes) by Levenberg-Marquardt on the reprojection error, with each marker's yaw,
  4. estimates each claw from its marker's own pose (cv2.solvePnP),
  5. snaps it to the nearest tube and runs the four-claw consistency check,
  6. re-solves the extrinsics from the snapped claws after every crawl cycle (dynamic update).
It never reads the truth; `truth.jsonl` is read only to score the estimates at the end.

    python3 -m venv .venv-ref && .venv-ref/bin/pip install -r reference/requirements.txt
    .venv-ref/bin/python reference/paper_method.py DATASET [--no-update] [--camera FILE] [--json OUT]

Geometry, numbering and the robot are sgloc's models (libs/geometry: tubesheet::hualong_one,
robot::RobotModel::paper_default), written out here.
"""

import argparse
import glob
import json
import math
import os
import sys
import time
import tomllib

import cv2
import numpy as np

# --- The tube sheet (sgloc_geometry::tubesheet::hualong_one) ---------------------------------
PITCH = 25.0
COL_DX = PITCH * math.sqrt(3) / 2
ORIGIN = (6.6844, 0.0)  # centre of tube (row 0, col 8)
FIRST_COL = 8
OUTLINE_CENTRE, OUTLINE_RADIUS, LANE_HALF = (1400.0, 0.0), 1550.0, 60.0


def tube_centre(row, col):
    c = col - FIRST_COL
    return (ORIGIN[0] + c * COL_DX, ORIGIN[1] + row * PITCH + (c % 2) * PITCH / 2)


def usable(x, y):
    return math.hypot(x - OUTLINE_CENTRE[0], y - OUTLINE_CENTRE[1]) <= OUTLINE_RADIUS and abs(y) >= LANE_HALF


def snap(x, y):
    """Nearest usable tube: ((row, col), centre, distance, margin to the runner-up)."""
    c0 = round((x - ORIGIN[0]) / COL_DX)
    found = []
    for c in range(c0 - 3, c0 + 4):
        shift = (c % 2) * PITCH / 2
        r0 = round((y - ORIGIN[1] - shift) / PITCH)
        for r in range(r0 - 3, r0 + 4):
            cx, cy = tube_centre(r, c + FIRST_COL)
            if usable(cx, cy):
                found.append((math.hypot(cx - x, cy - y), (r, c + FIRST_COL), (cx, cy)))
    found.sort()
    (d, tube, centre), second = found[0], found[1][0]
    return tube, centre, d, second - d


# --- The robot (sgloc_geometry::robot::RobotModel::paper_default) ----------------------------
MARKER_MM = 45.0
DEPTH_MM = 60.0
DX = 18 * 25 * math.sqrt(3) / 2
PATTERN = {1: (DX, 125.0), 2: (0.0, 125.0), 3: (0.0, 0.0), 4: (DX, 0.0)}
MARKER_OF = {1: 0, 2: 1, 3: 2, 4: 3}
H = MARKER_MM / 2
# Marker corners in its own frame, OpenCV's order (TL, TR, BR, BL).
OBJECT = np.array([[-H, H, 0], [H, H, 0], [H, -H, 0], [-H, -H, 0]], dtype=np.float64)


def marker_world_corners(claw_xy, yaw):
    """A marker centred on the claw axis, facing the camera: its (x, y) are world (x, -y) turned by yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for mx, my, _ in OBJECT:
        lx, ly = mx, -my
        out.append([claw_xy[0] + c * lx - s * ly, claw_xy[1] + s * lx + c * ly, -DEPTH_MM])
    return np.array(out, dtype=np.float64)


# --- Camera -----------------------------------------------------------------------------------
def calibrate(dataset, scenario):
    cal = scenario.get("calibration", {})
    cols, rows = cal.get("inner_corners", [9, 6])
    square = cal.get("square_mm", 25.0)
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    obj, img, size = [], [], None
    for path in sorted(glob.glob(os.path.join(dataset, "calibration", "*.png"))):
        gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        size = gray.shape[::-1]
        ok, corners = cv2.findChessboardCorners(gray, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            continue
        corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.0001))
        obj.append(grid)
        img.append(corners)
    if len(obj) < 3:
        sys.exit(f"{dataset}/calibration: the board was found in {len(obj)} views; 3 are needed")
    _, k, dist, _, _ = cv2.calibrateCamera(obj, img, size, None, None)
    return k, dist.ravel()


def load_camera(path):
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    k = fs.getNode("camera_matrix").mat()
    dist = fs.getNode("distortion_coefficients").mat().ravel()
    if k is None or dist is None:
        sys.exit(f"{path}: no camera_matrix / distortion_coefficients")
    # A fisheye file's four coefficients are cv::fisheye's, not the pinhole's k1 k2 p1 p2:
    # the marker corners are undistorted through it once detected, and the method then runs
    # on the pinhole K without distortion.
    model = fs.getNode("distortion_model")
    fisheye = not model.empty() and model.string() in ("equidistant", "fisheye")
    if fisheye and dist.size != 4:
        sys.exit(f"{path}: field `distortion_coefficients`: a fisheye takes 4, got {dist.size}")
    return k, dist, fisheye


# --- Extrinsics: LM over the pose and each marker's yaw --------------------------------------
def kabsch(a, b):
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return r, cb - r @ ca


def residuals(x, anchored, k, dist):
    rvec, tvec = x[:3], x[3:6]
    res = []
    for i, (claw_xy, corners) in enumerate(anchored):
        world = marker_world_corners(claw_xy, x[6 + i])
        proj, _ = cv2.projectPoints(world, rvec, tvec, k, dist)
        res.append((proj.reshape(-1, 2) - corners).ravel())
    return np.concatenate(res)


def solve_extrinsics(anchored, k, dist, start=None):
    """anchored: [(claw_xy, corners 4x2)], at least 3. Returns (rvec, tvec, rms px)."""
    poses = []
    for _, corners in anchored:
        ok, rvec, tvec = cv2.solvePnP(OBJECT, corners, k, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        poses.append((cv2.Rodrigues(rvec)[0], tvec.ravel()))
    if start is None:
        world = np.array([[xy[0], xy[1], -DEPTH_MM] for xy, _ in anchored])
        r, t = kabsch(world, np.array([p[1] for p in poses]))
    else:
        r, t = cv2.Rodrigues(start[0])[0], start[1]
    yaws = []
    for r_cm, _ in poses:
        xw = r.T @ (r_cm @ np.array([1.0, 0.0, 0.0]))
        yaws.append(math.atan2(xw[1], xw[0]))
    x = np.concatenate([cv2.Rodrigues(r)[0].ravel(), t, yaws])
    lam = 1e-3
    f = residuals(x, anchored, k, dist)
    cost = f @ f
    for _ in range(100):
        jac = np.empty((f.size, x.size))
        for j in range(x.size):
            step = 1e-6 * max(1.0, abs(x[j]))
            xp = x.copy()
            xp[j] += step
            jac[:, j] = (residuals(xp, anchored, k, dist) - f) / step
        a, g = jac.T @ jac, jac.T @ f
        improved = False
        for _ in range(20):
            delta = np.linalg.solve(a + lam * np.diag(np.diag(a)), -g)
            fn = residuals(x + delta, anchored, k, dist)
            if fn @ fn < cost:
                x, f, lam, improved = x + delta, fn, max(lam / 10, 1e-12), True
                break
            lam *= 10
        if not improved:
            break
        done = cost - f @ f < 1e-14 * cost
        cost = f @ f
        if done or np.abs(delta).max() < 1e-12:
            break
    return x[:3].copy(), x[3:6].copy(), math.sqrt(cost / (f.size / 2))


# --- Claws ------------------------------------------------------------------------------------
def claw_from_marker(corners, rvec, tvec, k, dist):
    """The paper's step: the marker's pose (PnP) taken into the world with the extrinsics."""
    ok, mr, mt = cv2.solvePnP(OBJECT, corners, k, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    mr, mt = cv2.solvePnPRefineLM(OBJECT, corners, k, dist, mr, mt, (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-15))
    r_cw = cv2.Rodrigues(rvec)[0]
    world = r_cw.T @ (mt.ravel() - tvec)
    return float(world[0]), float(world[1])


def consistency(snapped):
    """snapped: {claw: (tube, centre)}. Returns (verdict, corrected claw or None, its tube)."""
    claws = sorted(snapped)
    if len(claws) < 2:
        return "too_few", None, None
    origins = {c: (snapped[c][1][0] - PATTERN[c][0], snapped[c][1][1] - PATTERN[c][1]) for c in claws}
    best = []
    for i in claws:
        s = [j for j in claws if math.dist(origins[i], origins[j]) < PITCH / 2]
        if len(s) > len(best):
            best = s
    if len(best) == len(claws):
        return "consistent", None, None
    outliers = [c for c in claws if c not in best]
    if len(outliers) == 1 and len(best) >= 3:
        o = outliers[0]
        ox = sum(origins[c][0] for c in best) / len(best) + PATTERN[o][0]
        oy = sum(origins[c][1] for c in best) / len(best) + PATTERN[o][1]
        tube, centre, d, _ = snap(ox, oy)
        if d < PITCH / 2:
            return "corrected", o, (tube, centre)
    return "ambiguous", None, None


def main():
    parser = argparse.ArgumentParser(description="The paper's method on an sgloc dataset (reference implementation)")
    parser.add_argument("dataset")
    parser.add_argument("--no-update", action="store_true", help="without the dynamic extrinsic update")
    parser.add_argument("--camera", help="intrinsics file (OpenCV YAML) instead of calibrating on the dataset's views")
    parser.add_argument("--json", help="write the estimates here")
    args = parser.parse_args()

    with open(os.path.join(args.dataset, "scenario.toml"), "rb") as f:
        scenario = tomllib.load(f)
    install = scenario.get("install", {}).get("tubes", [[41, 43], [41, 25], [36, 25], [36, 43]])
    k, dist, fisheye = load_camera(args.camera) if args.camera else (*calibrate(args.dataset, scenario), False)
    fisheye_dist = dist if fisheye else None
    if fisheye:
        dist = np.zeros(5)
    events = [json.loads(l) for l in open(os.path.join(args.dataset, "events.jsonl")) if l.strip()]
    complete = {e["frame"]: e["cycle"] for e in events if e["kind"] == "cycle_complete"}
    frames = sorted(glob.glob(os.path.join(args.dataset, "frames", "*.png")))

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    params = cv2.aruco.DetectorParameters_create()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    params.cornerRefinementMaxIterations = 30
    params.cornerRefinementMinAccuracy = 0.01

    def load(index):
        # Decoding the PNG is not timed: sgloc's capture decodes too, and its benchmark preloads.
        return cv2.imread(frames[index], cv2.IMREAD_GRAYSCALE)

    def detect(gray):
        corners, ids, _ = cv2.aruco.detectMarkers(gray, dictionary, parameters=params)
        found = {}
        for c, i in zip(corners, [] if ids is None else ids.ravel()):
            c = c.reshape(4, 2).astype(np.float64)
            if fisheye_dist is not None:
                c = cv2.fisheye.undistortPoints(c.reshape(-1, 1, 2), k, fisheye_dist, P=k).reshape(4, 2)
            found[int(i)] = c
        return found

    timings, estimates = [], []
    extrinsics = None
    # Install: the first frame with three of the entry's markers.
    for index in range(len(frames)):
        if index in complete:
            sys.exit("the robot moved before three install markers were seen")
        gray = load(index)
        t0 = time.perf_counter()
        seen = detect(gray)
        anchored = [(tube_centre(*install[c - 1]), seen[MARKER_OF[c]]) for c in PATTERN if MARKER_OF[c] in seen]
        if len(anchored) >= 3:
            rvec, tvec, rms = solve_extrinsics(anchored, k, dist)
            extrinsics = (rvec, tvec)
            timings.append(time.perf_counter() - t0)
            break
    for index in sorted(complete):
        gray = load(index)
        t0 = time.perf_counter()
        seen = detect(gray)
        snapped, measured = {}, {}
        for claw, marker in MARKER_OF.items():
            if marker in seen:
                x, y = claw_from_marker(seen[marker], extrinsics[0], extrinsics[1], k, dist)
                tube, centre, d, margin = snap(x, y)
                measured[claw] = (x, y, d, margin)
                snapped[claw] = (tube, centre)
        verdict, corrected, fix = consistency(snapped)
        flags = {c: [] for c in snapped}
        if corrected is not None:
            snapped[corrected] = fix
            flags[corrected] = ["corrected", "needs_review"]
        elif verdict == "ambiguous":
            for c in snapped:
                flags[c] = ["needs_review"]
        if not args.no_update:
            trusted = [(snapped[c][1], seen[MARKER_OF[c]]) for c in snapped if not flags[c]]
            if len(trusted) >= 3:
                rvec, tvec, _ = solve_extrinsics(trusted, k, dist, start=extrinsics)
                extrinsics = (rvec, tvec)
        timings.append(time.perf_counter() - t0)
        for claw in sorted(measured):
            x, y, d, margin = measured[claw]
            estimates.append({
                "cycle": complete[index], "frame": index, "claw": claw, "x_mm": x, "y_mm": y,
                "tube": list(snapped[claw][0]), "distance_mm": d, "margin_mm": margin, "flags": flags[claw],
            })

    # Scoring only: the truth at the same frames.
    truth = {}
    for line in open(os.path.join(args.dataset, "truth.jsonl")):
        t = json.loads(line)
        truth[t["frame"]] = {c["claw"]: c for c in t["claws"]}
    errors = []
    for e in estimates:
        t = truth[e["frame"]][e["claw"]]
        e["error_mm"] = math.hypot(e["x_mm"] - t["x_mm"], e["y_mm"] - t["y_mm"])
        e["true_tube"] = t["tube"]
        errors.append(e["error_mm"])
    report = {
        "method": "paper (Python reference, OpenCV " + cv2.__version__ + ")",
        "dynamic_update": not args.no_update,
        "estimates": estimates,
        "mean_mm": sum(errors) / len(errors) if errors else None,
        "max_mm": max(errors) if errors else None,
        "in_true_tube": sum(1 for e in estimates if e["tube"] == e["true_tube"]),
        "ms_per_frame": 1000 * sum(timings) / len(timings) if timings else None,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    print(json.dumps({k: v for k, v in report.items() if k != "estimates"}))


if __name__ == "__main__":
    main()
