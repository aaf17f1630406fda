"""What sgloc recordings hold, read with the Rerun SDK's own reader: per entity path, its
component columns and the rows logged on the `frame` timeline (static data has columns and
no frame rows).

Usage: python3 tests/rrd_entities.py ENTITY[,ENTITY...] FILE.rrd [FILE.rrd ...]
Prints {entity: {"columns": [...], "frame_rows": n, "frames": [frame, ...]}} over all the
files (`frames` in file order, repeats kept, so a frame logged twice shows twice).
"""

import json
import sys

from rerun.experimental import RrdReader


def main() -> None:
    entities = sys.argv[1].split(",")
    out = {e: {"columns": [], "frame_rows": 0, "frames": []} for e in entities}
    for path in sys.argv[2:]:
        reader = RrdReader(path)
        if not reader.recordings():
            # The run's viewer layout (a blueprint, no recording data).
            continue
        store = reader.stream().collect()
        for entity in entities:
            try:
                table = store.reader(index="frame", contents=entity).to_arrow_table()
            except ValueError as e:
                # A segment logged before (or after) any frame has no `frame` timeline.
                if "Index 'frame' does not exist" in str(e):
                    continue
                raise
            data = [c for c in table.column_names if c.startswith(entity + ":")]
            out[entity]["columns"] = sorted(set(out[entity]["columns"]) | {c.split(":", 1)[1] for c in data})
            if data and "frame" in table.column_names:
                frames = table.column("frame").to_pylist()
                values = table.column(data[0]).to_pylist()
                rows = [f for f, v in zip(frames, values) if f is not None and v is not None]
                out[entity]["frame_rows"] += len(rows)
                out[entity]["frames"] += rows
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
