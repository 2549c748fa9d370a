"""A 3D Slicer markups file checked against Slicer's own schema (vendored in tests/data/slicer/)
and what Slicer's reader requires beyond it."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import jsonschema

SCHEMA_PATH = Path(__file__).parents[1] / "data" / "slicer" / "markups-schema-v1.0.3.json"
#: what Slicer's reader accepts as @schema (vtkMRMLMarkupsJsonStorageNode, lower-cased)
SLICER_ACCEPTED_SCHEMA = re.compile(r".*markups-schema-v1\.[0-9]+\.[0-9]+\.json#*$")


def problems(doc: Any, validator: jsonschema.Draft7Validator) -> list[str]:
    """Why ``doc`` is not a markups file Slicer reads as needlect means it: its schema's
    errors, and what the schema leaves optional but needlect states (the frame, the unit) or
    Slicer's reader requires beyond it (an @schema it accepts)."""
    found = [f"{list(e.absolute_path)}: {e.message}" for e in validator.iter_errors(doc)]
    if isinstance(doc, dict):
        schema = doc.get("@schema")
        if not isinstance(schema, str) or not SLICER_ACCEPTED_SCHEMA.match(schema.lower()):
            found.append(f"@schema {schema!r}: Slicer's reader refuses it")
        for i, m in enumerate(doc.get("markups") or []):
            if not isinstance(m, dict):
                continue
            if m.get("coordinateSystem") != "LPS":
                found.append(f"markup {i}: coordinateSystem {m.get('coordinateSystem')!r}")
            if m.get("coordinateUnits") != "mm":
                found.append(f"markup {i}: coordinateUnits {m.get('coordinateUnits')!r}")
    return found
