"""docs/json.md against the JSON needlect writes: the reference page cannot go stale.

The commands run here (calibrate, verify on a position and a posture check, compensate,
inspect, batch) write real output for a small synthetic study; every object in it (recursively,
and the items of lists of objects) must have a table in docs/json.md, every key of it a row,
every value the row's type, and every row a key that some output has (unless the row says it
is optional and when it appears).
"""

from __future__ import annotations

import csv
import json
import re
import shutil
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from needlect.app.cli import main
from needlect.synth.study import WrittenStudy

DOC = Path(__file__).resolve().parents[2] / "docs" / "json.md"
README = DOC.parents[1] / "README.md"

#: the JSON types a row's type cell may name (``number`` includes integers)
TYPES = ("string", "number", "boolean", "object", "array", "null")
#: outputs whose values are all text (a CSV's cells): their keys are checked, not their types
UNTYPED = {"summary.csv"}

Outputs = dict[str, list[Any]]


@dataclass
class Table:
    """The rows documented for one object: key -> (types, optional); a ``<...>`` key makes the
    object a map whose keys are data (its values are checked against that row)."""

    rows: dict[str, tuple[frozenset[str], bool]] = field(default_factory=dict)
    wildcard: frozenset[str] | None = None


def _cells(line: str) -> list[str]:
    """The cells of a Markdown table row (``\\|`` is a pipe inside a cell)."""
    parts = re.split(r"(?<!\\)\|", line.strip())
    return [p.strip().replace("\\|", "|") for p in parts[1:-1]]


def parse_reference(text: str) -> dict[tuple[str, str], Table]:
    """(output, object path) -> its documented rows, from the page's ``Object:`` lines and the
    tables that follow them (until the next heading or ``Object:`` line)."""
    tables: dict[tuple[str, str], Table] = {}
    targets: list[tuple[str, str]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        if line.startswith("#"):
            targets = []
        elif line.startswith("Object: "):
            targets = re.findall(r"`([^`]+)` → `([^`]+)`", line)
            assert targets, f"docs/json.md:{n}: an Object line names no `output` → `path`"
            for t in targets:
                tables.setdefault(t, Table())
        elif line.startswith("| `"):
            assert targets, f"docs/json.md:{n}: a key row outside an object's table"
            cells = _cells(line)
            assert len(cells) == 5 and all(cells), (
                f"docs/json.md:{n}: a row needs name, type, unit, frame and meaning: {line}"
            )
            name_cell, type_cell, _unit, _frame, meaning = cells
            m = re.fullmatch(r"`([^`]+)`( \*\(optional\)\*)?", name_cell)
            assert m, f"docs/json.md:{n}: the name cell is not `key` [*(optional)*]: {name_cell}"
            key, optional = m.group(1), m.group(2) is not None
            types = frozenset(re.findall(r"\b(" + "|".join(TYPES) + r")\b", type_cell))
            assert types, f"docs/json.md:{n}: no JSON type in {type_cell!r}"
            assert not optional or "when" in meaning, (
                f"docs/json.md:{n}: optional key {key!r} must say when it appears"
            )
            for t in targets:
                table = tables[t]
                if key.startswith("<"):
                    table.wildcard = types
                else:
                    assert key not in table.rows, f"docs/json.md:{n}: {t}: {key} documented twice"
                    table.rows[key] = (types, optional)
    return tables


def json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    assert isinstance(value, dict), type(value)
    return "object"


def _join(path: str, key: str) -> str:
    return f"{path}{key}" if path == "." else f"{path}.{key}"


def objects(value: Any, path: str = ".") -> Iterator[tuple[str, dict[str, Any]]]:
    """Every object in ``value`` with its path (``.``, ``.scans[]``, ``.provenance.options``)."""
    if isinstance(value, dict):
        yield path, value
        for k, v in value.items():
            yield from objects(v, _join(path, k))
    elif isinstance(value, list):
        for item in value:
            if isinstance(item, dict):
                yield from objects(item, f"{path}[]")


def check(tables: Mapping[tuple[str, str], Table], outputs: Outputs) -> list[str]:
    """Every way ``outputs`` and the documented ``tables`` disagree (empty: they agree)."""
    problems: list[str] = []
    seen: dict[tuple[str, str], set[str]] = {}
    for name, docs in outputs.items():
        assert docs, f"no output of {name} to check"
        for doc in docs:
            maps: list[str] = []  # the paths of maps whose keys are data: not descended into
            for path, obj in objects(doc):
                if any(path.startswith(m + ".") or path.startswith(m + "[]") for m in maps):
                    continue
                table = tables.get((name, path))
                if table is None:
                    problems.append(f"{name} {path}: an object without a table")
                    continue
                seen.setdefault((name, path), set()).update(obj)
                if table.wildcard is not None:
                    maps.append(path)
                for key, value in obj.items():
                    types = table.wildcard if table.wildcard is not None else None
                    if types is None:
                        if key not in table.rows:
                            problems.append(f"{name} {path}: key {key!r} is not documented")
                            continue
                        types = table.rows[key][0]
                    if name not in UNTYPED and json_type(value) not in types:
                        problems.append(
                            f"{name} {_join(path, key)}: a {json_type(value)}, documented as "
                            f"{' | '.join(sorted(types))}"
                        )
    for (name, path), table in tables.items():
        if name not in outputs:
            problems.append(f"{name}: documented, but no output of it was checked")
            continue
        if (name, path) not in seen:
            problems.append(f"{name} {path}: documented, but in no output")
            continue
        for key, (_types, optional) in table.rows.items():
            if not optional and key not in seen[(name, path)]:
                problems.append(f"{name} {path}: documented key {key!r} is in no output")
    return list(dict.fromkeys(problems))  # each once, not once per scan


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def outputs(small_sweep: WrittenStudy, tmp_path_factory: pytest.TempPathFactory) -> Outputs:
    """Real output of every command that writes JSON, on small synthetic studies."""
    tmp = tmp_path_factory.mktemp("json_reference")
    small = ["--rows", "128", "--cols", "128", "--pixel-mm", "0.8", "--noise-hu", "20"]
    checks = {
        "position": ["--kind", "position-check", "--stop", "40", "--step", "20"],
        "posture": ["--kind", "posture-check", "--axis", "phi_a", "--stop", "10", "--step", "10"],
    }
    assert main(["calibrate", str(small_sweep.root), "--out", str(tmp / "cal"), "--jobs", "1"]) == 0
    calibration = tmp / "cal" / "calibration.json"
    verifications = []
    for name, kind in checks.items():
        assert main(["synth", str(tmp / name), *kind, *small]) == 0
        out = tmp / f"{name}-v"
        assert main(["verify", str(tmp / name), "--out", str(out), "--jobs", "1"]) == 0
        verifications.append(_read_json(out / "verification.json"))
        judged = tmp / f"{name}-j"
        against = ["--calibration", str(calibration), "--jobs", "1"]
        assert main(["verify", str(tmp / name), "--out", str(judged), *against]) == 0
        verifications.append(_read_json(judged / "verification.json"))
    mount = ["--kind", "mount-sweep", "--stop", "40", "--needle-length-mm", "40"]
    assert main(["synth", str(tmp / "mount"), *mount, "--rows", "192", "--cols", "192"]) == 0
    assert (
        main(["calibrate", str(tmp / "mount"), "--out", str(tmp / "mount-c"), "--jobs", "1"]) == 0
    )
    target = ["--target-d", "10", "20", "30", "5", "-5", "--json", str(tmp / "c.json")]
    assert main(["compensate", "--calibration", str(calibration), *target]) == 0
    plan = ["plan", "--thickness-mm", "2.5", "--json", str(tmp / "p.json")]
    assert main(plan) == 0
    assert main([*plan[:-1], str(tmp / "p2.json"), "--lever-arm-mm", "200"]) == 0
    assert main(["inspect", str(small_sweep.root), "--json", str(tmp / "i.json")]) == 0
    (tmp / "posture" / "notes.txt").write_text("a file inspect skips\n", encoding="utf-8")
    assert main(["inspect", str(tmp / "posture"), "--json", str(tmp / "i2.json")]) == 0
    archive = tmp / "archive"
    shutil.copytree(tmp / "position", archive / "position")
    assert main(["batch", str(archive), "--out", str(tmp / "batch"), "--jobs", "1"]) == 0
    with (tmp / "batch" / "summary.csv").open(encoding="utf-8", newline="") as f:
        summary = list(csv.DictReader(f))
    return {
        "calibration.json": [_read_json(calibration)],
        "plan --json": [_read_json(tmp / "p.json"), _read_json(tmp / "p2.json")],
        "calibration.json (mount-sweep)": [_read_json(tmp / "mount-c" / "calibration.json")],
        "verification.json": [
            *verifications,
            _read_json(tmp / "batch" / "position" / "verification.json"),
        ],
        "compensate --json": [_read_json(tmp / "c.json")],
        "inspect --json": [_read_json(tmp / "i.json"), _read_json(tmp / "i2.json")],
        "summary.csv": summary,
        "batch-state.json": [_read_json(tmp / "batch" / "position" / "batch-state.json")],
    }


def test_every_key_written_is_documented_and_every_documented_key_written(outputs: Outputs) -> None:
    tables = parse_reference(DOC.read_text(encoding="utf-8"))
    problems = check(tables, outputs)
    assert not problems, "docs/json.md and the JSON needlect writes disagree:\n" + "\n".join(
        problems
    )


def test_the_check_finds_an_undocumented_key_a_stale_row_and_a_wrong_type() -> None:
    """The checker itself: a page and an output that disagree in each way are caught."""
    page = "\n".join(
        [
            "Object: `x.json` → `.`",
            "",
            "| key | type | unit | frame | meaning |",
            "|---|---|---|---|---|",
            "| `a` | number \\| null | mm | CT | a |",
            "| `gone` | string | – | – | no longer written |",
            "| `later` *(optional)* | string | – | – | only when asked for |",
            "| `m` | object | – | – | a map |",
            "",
            "Object: `x.json` → `.m`",
            "",
            "| `<file>` | string | – | – | digest |",
        ]
    )
    tables = parse_reference(page)
    good = {"x.json": [{"a": 1.5, "gone": "g", "m": {"f1": "d1"}}]}
    assert check(tables, good) == []
    bad = {"x.json": [{"a": "1.5", "new": 1, "m": {"f1": 2}, "n": {"k": 1}}]}
    problems = "\n".join(check(tables, bad))
    assert "key 'new' is not documented" in problems
    assert "'gone' is in no output" in problems
    assert "x.json .a: a string" in problems
    assert "x.json .m.f1: a number" in problems
    assert "x.json .n: an object without a table" in problems
    assert "later" not in problems  # optional


def test_the_readme_points_to_the_reference_instead_of_listing_the_keys() -> None:
    readme = README.read_text(encoding="utf-8")
    assert "(docs/json.md)" in readme
    # the per-scan keys live in the reference page, not in a paragraph of the README
    assert "`direction_bias_bound_deg`" not in readme
