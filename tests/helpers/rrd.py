"""Reading a saved Rerun recording back in tests (``rerun.chunk.RrdReader``, needs only pyarrow)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any


def read_rrd(path: Path) -> dict[str, list[Any]]:
    """entity path -> record batches of the recording store."""
    from rerun.chunk import RrdReader

    out: dict[str, list[Any]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def column(batches: list[Any], name: str) -> list[Any]:
    """Every row of column ``name`` (a component or a timeline) across ``batches``."""
    values: list[Any] = []
    for rb in batches:
        if name in rb.schema.names:
            values += rb.column(name).to_pylist()
    return values
