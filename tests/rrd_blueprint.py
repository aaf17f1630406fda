"""Reads the viewer layout (the Rerun blueprint) back from an sgloc run's .rrd files.

Usage: python3 tests/rrd_blueprint.py FILE.rrd [FILE.rrd ...]
Prints one JSON object: {"blueprints": [{"file", "application_id", "views": [{"name", "class",
"origin", "contents"}], "containers": [{"kind", "children"}], "root": id, "auto_views"}]}.
Used by the integration tests so they check the layout with Rerun's own reader.
"""

import json
import sys
import uuid

from rerun.experimental import RrdReader


def first(values):
    for v in values:
        if v is not None:
            while isinstance(v, list) and len(v) == 1:
                v = v[0]
            return v
    return None


def as_id(value) -> str:
    """A blueprint id (16 bytes) as the UUID its entity path uses."""
    if isinstance(value, list) and len(value) == 16:
        return str(uuid.UUID(bytes=bytes(value)))
    return str(value)


def layout(path: str, entry) -> dict:
    store = RrdReader(path).stream(store=entry).collect()
    table = store.reader(index="blueprint", contents="/**").to_arrow_table()
    entities: dict = {}
    for name in table.column_names:
        if ":" not in name:
            continue
        entity, component = name.split(":", 1)
        entities.setdefault(entity, {})[component] = table.column(name).to_pylist()
    views, containers = [], []
    for entity, comps in entities.items():
        if entity.startswith("/view/") and entity.count("/") == 2:
            contents = entities.get(entity + "/ViewContents", {}).get("ViewContents:query", [])
            queries = first(contents)
            views.append({
                "id": entity.split("/")[2],
                "name": first(comps.get("ViewBlueprint:display_name", [])),
                "class": first(comps.get("ViewBlueprint:class_identifier", [])),
                "origin": first(comps.get("ViewBlueprint:space_origin", [])),
                "contents": queries if isinstance(queries, list) else [queries],
            })
        elif entity.startswith("/container/"):
            children = first(comps.get("ContainerBlueprint:contents", [])) or []
            containers.append({
                "id": entity.split("/")[2],
                "kind": first(comps.get("ContainerBlueprint:container_kind", [])),
                "children": [str(c) for c in (children if isinstance(children, list) else [children])],
            })
    viewport = entities.get("/viewport", {})
    return {
        "file": path,
        "application_id": str(entry.application_id),
        "views": views,
        "containers": containers,
        "root": as_id(first(viewport.get("ViewportBlueprint:root_container", []))),
        "auto_views": first(viewport.get("ViewportBlueprint:auto_views", [])),
    }


def main() -> None:
    out = []
    for path in sys.argv[1:]:
        for entry in RrdReader(path).blueprints():
            out.append(layout(path, entry))
    json.dump({"blueprints": out}, sys.stdout, default=str)


if __name__ == "__main__":
    main()
