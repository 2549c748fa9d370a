"""study.toml validation and scan -> series resolution."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needlect.errors import InvalidInputError, ManifestError
from needlect.io.manifest import load_study, parse_study
from needlect.io.resolve import resolve_scans


def _study(tmp_path: Path, text: str, folders: tuple[str, ...] = ("scan_00", "scan_01")) -> Path:
    for f in folders:
        (tmp_path / f).mkdir(parents=True, exist_ok=True)
    (tmp_path / "study.toml").write_text(text, encoding="utf-8")
    return tmp_path


GOOD = """\
kind = "offset-sweep"

[[scan]]
path = "scan_00"
y_w_mm = 0.0
ideal_direction_ct = [0.0, 2.0e-4, 1.0]

[[scan]]
series_number = 7
y_w_mm = 20
"""


def test_the_needles_bevel(tmp_path: Path) -> None:
    """The bevel's face reaches diameter / tan(bevel) back from the point: 1.27 / tan 25° =
    2.7235 mm for the default 18 G needle, 0.9 / tan 30° = 1.5588 mm for a 20 G one; a square
    cut or no bevel given is 0."""
    assert load_study(_study(tmp_path / "none", GOOD)).bevel_face_mm == 0.0
    study = load_study(_study(tmp_path / "b25", "needle_bevel_deg = 25\n" + GOOD))
    assert study.needle_bevel_deg == 25.0 and study.needle_diameter_mm == 1.27
    assert study.bevel_face_mm == pytest.approx(2.7235, abs=1e-4)
    text = "needle_bevel_deg = 30.0\nneedle_diameter_mm = 0.9\n" + GOOD
    assert load_study(_study(tmp_path / "b30", text)).bevel_face_mm == pytest.approx(
        1.5588, abs=1e-4
    )
    square = load_study(_study(tmp_path / "b90", "needle_bevel_deg = 90\n" + GOOD))
    assert square.bevel_face_mm == 0.0


def test_good_manifest_parses(tmp_path: Path) -> None:
    study = load_study(_study(tmp_path, GOOD))
    assert study.kind == "offset-sweep"
    assert [s.y_w_mm for s in study.scans] == [0.0, 20.0]
    assert study.scans[0].path == "scan_00"
    assert study.scans[1].series_number == 7
    # the direction is normalised
    d = study.scans[0].ideal_direction_ct
    assert d is not None and math.isclose(math.hypot(*d), 1.0)
    assert study.scans[0].line == 3 and study.scans[1].line == 8
    assert math.isclose(study.tolerance_deg, 1.4325, abs_tol=1e-4)
    assert len(study.manifest_sha256) == 64


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = "forty"\n',
            ["[[scan]] #1", "line 4", "y_w_mm", "must be a number", "'forty'"],
        ),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = nan\n',
            ["line 4", "y_w_mm", "finite"],
        ),
        ('kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = inf\n', ["y_w_mm", "finite"]),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\nywmm = 3\n',
            ["line 5", "unknown key", "ywmm"],
        ),
        (
            'kind = "offset-sweep"\ncolour = "red"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n',
            ["line 2", "unknown top-level key", "colour"],
        ),
        (
            'kind = "offset-sweep"\nneedle_bevel_deg = 3\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n',
            ["line 2", "needle_bevel_deg", "5..90"],
        ),
        (
            'kind = "offset-sweep"\nneedle_bevel_deg = 120\n[[scan]]\npath = "scan_00"\n'
            "y_w_mm = 0\n",
            ["line 2", "needle_bevel_deg", "outside"],
        ),
        (
            'kind = "offset-sweep"\nneedle_bevel_deg = "25"\n[[scan]]\npath = "scan_00"\n'
            "y_w_mm = 0\n",
            ["needle_bevel_deg", "must be a number"],
        ),
        (
            'kind = "offset-sweep"\nneedle_diameter_mm = 0\n[[scan]]\npath = "scan_00"\n'
            "y_w_mm = 0\n",
            ["line 2", "needle_diameter_mm", "0.1..10"],
        ),
        ('kind = "sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n', ["line 1", "kind", "sweep"]),
        ('[[scan]]\npath = "scan_00"\ny_w_mm = 0\n', ["kind", "required"]),
        ('kind = "offset-sweep"\n', ["no [[scan]]"]),
        ('kind = "offset-sweep"\n[[scan]]\ny_w_mm = 0\n', ["line 2", "exactly one of"]),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\nseries_number = 2\ny_w_mm = 0\n',
            ["exactly one of", "path, series_number"],
        ),
        ('kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\n', ["y_w_mm", "required"]),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "../elsewhere"\ny_w_mm = 0\n',
            ["line 3", "path", "leaves the study"],
        ),
        ('kind = "offset-sweep"\n[[scan]]\npath = "/etc"\ny_w_mm = 0\n', ["path", "absolute"]),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "missing"\ny_w_mm = 0\n',
            ["path", "does not exist"],
        ),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n'
            "ideal_direction_ct = [0, 0, 0]\n",
            ["ideal_direction_ct", "zero vector"],
        ),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n'
            "ideal_direction_ct = [0, 3, 0]\n",
            ["ideal_direction_ct", "unit vector"],
        ),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n'
            "ideal_direction_ct = [0, 1]\n",
            ["ideal_direction_ct", "3 numbers"],
        ),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n'
            '[[scan]]\npath = "scan_00/"\ny_w_mm = 20\n',
            ["[[scan]] #2", "duplicate scan"],
        ),
        (
            'kind = "offset-sweep"\n[[scan]]\nseries_number = 1.5\ny_w_mm = 0\n',
            ["series_number", "integer"],
        ),
        (
            'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 1e9\n',
            ["y_w_mm", "plausible range"],
        ),
        ('kind = "position-check"\n[[scan]]\npath = "scan_00"\n', ["commanded_d_mm", "required"]),
        (
            'kind = "posture-check"\n[[scan]]\npath = "scan_00"\nphi_a_deg = 10\n',
            ["phi_a_deg and phi_b_deg"],
        ),
        ('kind = "offset-sweep"\n[[scan]\npath = "scan_00"\n', ["malformed TOML", "line 2"]),
    ],
)
def test_bad_manifest_names_the_culprit(tmp_path: Path, text: str, needles: list[str]) -> None:
    root = _study(tmp_path, text)
    with pytest.raises(ManifestError) as info:
        load_study(root)
    message = str(info.value)
    assert "study.toml" in message
    for needle in needles:
        assert needle in message, f"{needle!r} not in {message!r}"


def test_every_problem_of_a_scan_is_told_at_once(tmp_path: Path) -> None:
    """Each bad field of one [[scan]], and the top level's, each placed in one form: the
    entry (none at the top level), then the line."""
    text = (
        'kind = "offset-sweep"\ncolour = 1\n[[scan]]\npath = "missing"\ny_w_mm = "forty"\n'
        "phi_a_deg = 100\nlabel = 3\n"
    )
    root = _study(tmp_path, text)
    with pytest.raises(ManifestError) as info:
        load_study(root)
    top = "description, kind, needle_bevel_deg, needle_diameter_mm, scan, tolerance_deg, "
    assert str(info.value) == (
        f"{root / 'study.toml'}: 5 problems:\n"
        f"  line 2: colour: unknown top-level key colour (allowed: {top}tolerance_mm)\n"
        f"  [[scan]] #1, line 4: path: 'missing' does not exist under {root}\n"
        "  [[scan]] #1, line 5: y_w_mm: must be a number, got str 'forty'\n"
        "  [[scan]] #1, line 6: phi_a_deg: 100 is outside the plausible range [-90, 90]\n"
        "  [[scan]] #1, line 7: label: must be a string, got 3"
    )
    # one problem alone: the manifest, then the same place
    with pytest.raises(ManifestError) as info:
        parse_study(root, 'kind = "offset-sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = "forty"\n')
    assert str(info.value) == (
        f"{root / 'study.toml'}: [[scan]] #1, line 4: y_w_mm: must be a number, got str 'forty'"
    )
    with pytest.raises(ManifestError) as info:
        parse_study(root, 'kind = "sweep"\n[[scan]]\npath = "scan_00"\ny_w_mm = 0\n')
    assert str(info.value).startswith(f"{root / 'study.toml'}: line 1: kind: must be one of ")


def test_symlink_out_of_study_is_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    root = tmp_path / "study"
    root.mkdir()
    (root / "link").symlink_to(outside)
    (root / "study.toml").write_text('kind = "offset-sweep"\n[[scan]]\npath = "link"\ny_w_mm = 0\n')
    with pytest.raises(ManifestError, match="outside the study"):
        load_study(root)


def test_missing_folder_and_manifest(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="no such folder"):
        load_study(tmp_path / "nope")
    with pytest.raises(ManifestError, match=r"no study\.toml"):
        load_study(tmp_path)


def test_non_utf8_manifest(tmp_path: Path) -> None:
    (tmp_path / "study.toml").write_bytes(b'kind = "offset-sweep"\n\xff\xfe\n')
    with pytest.raises(ManifestError, match="UTF-8"):
        load_study(tmp_path)


@dataclass(frozen=True)
class FakeSeries:
    series_uid: str
    series_number: int | None
    files: tuple[str, ...]


def test_resolution(tmp_path: Path) -> None:
    root = _study(tmp_path, GOOD, folders=("scan_00", "other"))
    a = FakeSeries("1.2.3", 3, (str(root / "scan_00" / "f1"), str(root / "scan_00" / "f2")))
    b = FakeSeries("1.2.4", 7, (str(root / "other" / "g1"),))
    c = FakeSeries("1.2.5", 8, (str(root / "other" / "g2"),))
    resolved = resolve_scans(load_study(root), [a, b, c])
    assert [r.series.series_uid for r in resolved] == ["1.2.3", "1.2.4"]


def test_resolution_errors(tmp_path: Path) -> None:
    root = _study(tmp_path, GOOD, folders=("scan_00",))
    study = load_study(root)
    f = str(root / "scan_00" / "x")
    with pytest.raises(ManifestError, match=r"#2.*series_number = 7.*matches no CT series"):
        resolve_scans(study, [FakeSeries("1", 3, (f,))])
    with pytest.raises(ManifestError, match=r"#1.*matches 2 series"):
        resolve_scans(study, [FakeSeries("1", 3, (f,)), FakeSeries("2", 7, (f,))])
    # both scans naming the same series
    same = "kind = 'offset-sweep'\n[[scan]]\npath='scan_00'\ny_w_mm=0\n"
    same += "[[scan]]\nseries_number=3\ny_w_mm=20\n"
    (root / "study.toml").write_text(same)
    with pytest.raises(ManifestError, match="same series"):
        resolve_scans(load_study(root), [FakeSeries("1", 3, (f,))])


_toml_value = st.one_of(
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.booleans(),
    st.lists(st.floats(allow_nan=True), max_size=4),
)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    kind=st.sampled_from(["offset-sweep", "position-check", "posture-check", "bogus"]),
    fields=st.dictionaries(
        st.sampled_from(
            [
                "path",
                "series_uid",
                "series_number",
                "y_w_mm",
                "ideal_direction_ct",
                "commanded_d_mm",
                "phi_a_deg",
                "phi_b_deg",
                "label",
                "junk",
            ]
        ),
        _toml_value,
        max_size=6,
    ),
)
def test_random_manifests_end_in_study_or_manifest_error(
    tmp_path: Path, kind: str, fields: dict[str, object]
) -> None:
    def fmt(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return (
                "nan"
                if math.isnan(v)
                else ("inf" if v > 0 else "-inf")
                if math.isinf(v)
                else repr(v)
            )
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return str(v)

    text = f'kind = "{kind}"\n[[scan]]\n' + "".join(f"{k} = {fmt(v)}\n" for k, v in fields.items())
    try:
        study = parse_study(tmp_path, text)
    except ManifestError as exc:
        assert "study.toml" in str(exc)
    else:
        assert study.kind == kind and len(study.scans) == 1


def test_resolved_path_is_pathlibs_resolve_through_links_and_dots(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The per-folder shortcut of resolved_path gives what Path.resolve gives: through a linked
    folder, for a linked file, with '..' in the path, for a relative path and a missing file."""
    from needlect.io.resolve import resolved_path

    real = tmp_path / "real"
    (real / "sub").mkdir(parents=True)
    (real / "sub" / "a.dcm").write_bytes(b"x")
    (tmp_path / "linkdir").symlink_to(real)
    (real / "b.dcm").symlink_to(real / "sub" / "a.dcm")
    monkeypatch.chdir(real)
    for p in [
        str(tmp_path / "linkdir" / "sub" / "a.dcm"),
        str(real / "b.dcm"),
        str(real / "sub" / ".." / "sub" / "a.dcm"),
        str(real / "sub" / ".."),
        "sub/a.dcm",
        "b.dcm",
        str(real / "sub" / "missing.dcm"),
        str(tmp_path / "linkdir"),
    ]:
        assert resolved_path(p) == str(Path(p).resolve()), p
