"""Export a flight log as CSV: one file per topic.

File name: the topic without its leading slash, ``/`` replaced by ``_``, plus ``.csv``
(``/vehicle/1/state`` -> ``vehicle_1_state.csv``). Columns: ``log_time_ns``, ``t_s``
(seconds since mission start), then the message fields in first-seen order; nested objects
are flattened with dots (``timestamp.sec``), lists are written as JSON text in one cell.
Missing fields are empty cells.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from bridge.flightlog.reader import FlightLog


def csv_name(topic: str) -> str:
    name = topic.strip("/").replace("/", "_") or "root"
    return f"{name}.csv"


def flatten(obj: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in obj.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        elif isinstance(value, list):
            out[name] = json.dumps(value, separators=(",", ":"))
        else:
            out[name] = value
    return out


def export_csv(log: FlightLog, out_dir: Path) -> dict[str, Path]:
    """Write one CSV per topic under ``out_dir`` (created); returns topic -> file."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[str, list[dict[str, Any]]] = {}
    for m in log.messages:
        row = {"log_time_ns": m.log_time_ns, "t_s": log.t_s(m)}
        row.update(flatten(m.data))
        rows.setdefault(m.topic, []).append(row)
    written: dict[str, Path] = {}
    for topic, topic_rows in rows.items():
        columns: dict[str, None] = {}
        for row in topic_rows:
            columns.update(dict.fromkeys(row))
        path = out_dir / csv_name(topic)
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(columns), restval="")
            writer.writeheader()
            writer.writerows(topic_rows)
        written[topic] = path
    return written
