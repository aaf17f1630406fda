"""Reads marker corners and frame counts back from sgloc .rrd recordings with the Rerun SDK.

Usage: python3 tests/rrd_query.py FILE.rrd [FILE.rrd ...]
Prints one JSON object: {"files": {path: {"markers": {frame: [[id, x, y], ...]},
"frames": [frame, ...], "recording_id": ..., "application_id": ...}}}.
Used by the integration tests so they check the recordings with Rerun's own reader.
"""

import json
import sys

import pyarrow as pa
from rerun.experimental import RrdReader


def column(table: pa.Table, suffix: str):
    for name in table.column_names:
        if name.endswith(suffix):
            return table.column(name).to_pylist()
    return None


def query(path: str) -> dict:
    reader = RrdReader(path)
    entries = reader.recordings()
    out = {"markers": {}, "frames": []}
    if not entries:
        # The run's viewer layout (a blueprint, no recording data).
        return out
    store = reader.stream().collect()
    if entries:
        out["recording_id"] = str(getattr(entries[0], "recording_id", ""))
        out["application_id"] = str(getattr(entries[0], "application_id", ""))
    try:
        corners = store.reader(index="frame", contents="/camera/image/marker_corners").to_arrow_table()
    except ValueError as e:
        # A stage killed before its first frame (a busy machine's slow start) logged no frame:
        # its recording has no frame index, and no markers or images to read.
        if "Index 'frame' does not exist" in str(e):
            return out
        raise
    frames = column(corners, "frame") or []
    positions = column(corners, "Points2D:positions") or []
    class_ids = column(corners, "Points2D:class_ids") or []
    for frame, pts, ids in zip(frames, positions, class_ids):
        if pts is None:
            continue
        out["markers"][str(frame)] = [[int(i), float(p[0]), float(p[1])] for p, i in zip(pts, ids or [])]
    images = store.reader(index="frame", contents="/camera/image").to_arrow_table()
    blob = column(images, "EncodedImage:blob") or column(images, "Image:buffer") or []
    out["frames"] = sorted(int(f) for f, b in zip(column(images, "frame") or [], blob) if b is not None)
    return out


def main() -> None:
    result = {"files": {path: query(path) for path in sys.argv[1:]}}
    json.dump(result, sys.stdout)


if __name__ == "__main__":
    main()
