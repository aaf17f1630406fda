"""The text log lines of sgloc recordings, read with the Rerun SDK's own reader.

Usage: python3 tests/rrd_text.py ENTITY FILE.rrd [FILE.rrd ...]
Prints a JSON list of the entity's `TextLog` texts over all the files, in file order.
"""

import json
import sys

from rerun.experimental import RrdReader


def main() -> None:
    entity = sys.argv[1]
    texts = []
    for path in sys.argv[2:]:
        reader = RrdReader(path)
        if not reader.recordings():
            continue
        store = reader.stream().collect()
        for index in ("frame", "log_time"):
            try:
                table = store.reader(index=index, contents=entity).to_arrow_table()
            except ValueError:
                continue
            column = next((c for c in table.column_names if c.startswith(entity + ":") and c.endswith("text")), None)
            if column is None:
                continue
            for value in table.column(column).to_pylist():
                if value is None:
                    continue
                texts.extend(value if isinstance(value, list) else [value])
            break
    print(json.dumps(texts))


if __name__ == "__main__":
    main()
