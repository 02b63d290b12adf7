"""Print, as JSON, what Rerun loaded for the /rig3r/ entities of an .rrd.

Usage: python rrd_rig3r.py OUT.rrd [PREFIX]
Output: {entity: {"columns": [...], "rows": n, "values": {column: [per-row value]}}}
for every entity under PREFIX (default /rig3r/), leaving out the raw
McapChannel/McapSchema columns. Used by tests/rerun_loader.rs and the
`rerun`-feature tests of src/out/rrd.rs, which assert on the values.
"""

import json
import sys

import rerun.chunk


def main() -> None:
    prefix = sys.argv[2] if len(sys.argv) > 2 else "/rig3r/"
    entities = {}
    for chunk in rerun.chunk.RrdReader(sys.argv[1]).stream():
        if not chunk.entity_path.startswith(prefix):
            continue
        batch = chunk.to_record_batch()
        names = [
            n
            for n in batch.schema.names
            if ":" in n and not n.startswith(("McapChannel", "McapSchema", "rerun."))
        ]
        if not names:
            continue
        entity = entities.setdefault(
            chunk.entity_path, {"columns": [], "rows": 0, "values": {}}
        )
        entity["rows"] += batch.num_rows
        for name in names:
            if name not in entity["columns"]:
                entity["columns"].append(name)
            entity["values"].setdefault(name, []).extend(batch.column(name).to_pylist())
    json.dump(entities, sys.stdout, default=str)


if __name__ == "__main__":
    main()
