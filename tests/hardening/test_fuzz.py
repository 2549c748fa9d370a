"""Fuzzing (issue 6): the DICOM loader and the manifest parser on hostile input.

Property: every input ends in a result or a domain error (:class:`NeedlectError`), never another
exception, a hang or a memory blow-up.

* DICOM: valid phantom files (explicit and implicit VR, deflate, RLE, JPEG-LS, JPEG 2000, JPEG
  Lossless, 12-bit JPEG Extended) are
  mutated (byte flips, byte runs, truncations, splices of two files, header-field and
  element-length overwrites) and a small series with one or more mutated files goes through
  :func:`~needlect.io.folder.index_folder` and :func:`~needlect.io.pixels.load_series`.  A
  loaded volume must be finite and have the header's shape; memory is checked through the
  process' peak RSS.
* Manifests: random documents over the manifest's vocabulary (any TOML value type, NaN/inf,
  paths with ``..``, absolute, symlinks out, unicode), random mutations of a valid
  ``study.toml`` and raw bytes go through :func:`~needlect.io.manifest.load_study`; a study that
  parses has every scan confined to the study and finite numbers.

The normal run is bounded (``NEEDLECT_FUZZ_EXAMPLES`` examples per test, default 600, well under a
minute in all).  The long run (docs/hardening.md)::

    NEEDLECT_FUZZ_EXAMPLES=20000 .venv/bin/pytest tests/hardening/test_fuzz.py -p no:cacheprovider

A hang guard (faulthandler) kills the run with a traceback if one example takes minutes.
"""

from __future__ import annotations

import faulthandler
import io
import math
import os
import resource
import shutil
import sys
import tempfile
import warnings
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydicom import dcmread
from pydicom.uid import ImplicitVRLittleEndian

from needlect.errors import NeedlectError
from needlect.io.folder import index_folder
from needlect.io.manifest import load_study
from needlect.io.pixels import load_series
from needlect.io.study import Study
from needlect.limits import MAX_PIXEL_BYTES_PER_FILE
from needlect.synth.dicom_writer import DicomWriteOptions, write_ct_series
from tests.helpers.dicom_factory import truth_volume
from tests.helpers.hostile import run_hostile

EXAMPLES = int(os.environ.get("NEEDLECT_FUZZ_EXAMPLES", "600"))
#: The loader's design bound: a header may claim up to MAX_PIXEL_BYTES_PER_FILE of pixels, which
#: a decoder then allocates and which becomes float32 (x2).  A hostile header within that limit
#: legitimately costs hundreds of MiB (seen in the long run: +550 MiB), so the check is against
#: the design bound, not against the tiny seeds.  Lower MAX_PIXEL_BYTES_PER_FILE to tighten it.
MAX_RSS_GROWTH_BYTES = 3 * MAX_PIXEL_BYTES_PER_FILE
HANG_GUARD_S = 300.0

FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=EXAMPLES <= 1000,  # the bounded run is reproducible; the long run explores
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

TRANSFER_SYNTAXES = {
    "explicit": "1.2.840.10008.1.2.1",
    "deflate": "1.2.840.10008.1.2.1.99",
    "rle": "1.2.840.10008.1.2.5",
    "jpeg-ls": "1.2.840.10008.1.2.4.80",
    "jpeg2000": "1.2.840.10008.1.2.4.90",
    "jpeg-lossless": "1.2.840.10008.1.2.4.70",
    "jpeg-12bit": "1.2.840.10008.1.2.4.51",
    "htj2k": "1.2.840.10008.1.2.4.201",
}
#: write options a syntax needs (JPEG Extended holds 12-bit unsigned samples)
SEED_STORAGE: dict[str, dict[str, Any]] = {"jpeg-12bit": {"storage": "uint16", "bits_stored": 12}}

#: Header fields worth overwriting with hostile values: (group, element) little endian.
HOT_TAGS = [
    b"\x28\x00\x10\x00",  # Rows
    b"\x28\x00\x11\x00",  # Columns
    b"\x28\x00\x00\x01",  # BitsAllocated
    b"\x28\x00\x01\x01",  # BitsStored
    b"\x28\x00\x08\x00",  # NumberOfFrames
    b"\xe0\x7f\x10\x00",  # PixelData
    b"\x20\x00\x32\x00",  # ImagePositionPatient
    b"\x20\x00\x37\x00",  # ImageOrientationPatient
    b"\x28\x00\x30\x00",  # PixelSpacing
    b"\x28\x00\x53\x10",  # RescaleSlope
    b"\x02\x00\x10\x00",  # TransferSyntaxUID
]


@pytest.fixture(autouse=True)
def _hang_guard() -> Iterator[None]:
    faulthandler.dump_traceback_later(HANG_GUARD_S, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


# --------------------------------------------------------------------------- DICOM
@pytest.fixture(scope="module")
def seed_series(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[bytes]]:
    """Four-slice 32x36 series in every transfer syntax, as bytes."""
    base = tmp_path_factory.mktemp("fuzz_seeds")
    vol = truth_volume(n=4, rows=32, cols=36)
    out: dict[str, list[bytes]] = {}
    for i, (name, ts) in enumerate(TRANSFER_SYNTAXES.items()):
        files = write_ct_series(
            vol,
            base / name,
            DicomWriteOptions(
                series_number=i + 1, transfer_syntax=ts, seed=i, **SEED_STORAGE.get(name, {})
            ),
        )
        out[name] = [f.read_bytes() for f in files]
        if name == "explicit":  # the writer does not do implicit VR: convert with pydicom
            implicit = []
            for f in files:
                ds = dcmread(f)
                ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
                buf = io.BytesIO()
                ds.save_as(buf, implicit_vr=True, little_endian=True)
                implicit.append(buf.getvalue())
            out["implicit"] = implicit
    return out


@st.composite
def mutations(draw: st.DrawFn, data: bytes, other: bytes) -> bytes:
    """One file's bytes after 1-4 random mutations (some aimed at the header fields)."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        if not buf:
            break
        kind = draw(
            st.sampled_from(["flip", "run", "truncate", "splice", "field", "length", "insert"])
        )
        n = len(buf)
        if kind == "flip":
            for _ in range(draw(st.integers(1, 16))):
                i = draw(st.integers(0, n - 1))
                buf[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "run":
            i = draw(st.integers(0, n - 1))
            value = draw(st.sampled_from([0x00, 0xFF, 0x7F, 0x80]))
            buf[i : i + draw(st.integers(1, 64))] = bytes([value]) * min(64, n - i)
        elif kind == "truncate":
            del buf[draw(st.integers(0, n - 1)) :]
        elif kind == "splice":
            i, j = draw(st.integers(0, n)), draw(st.integers(0, len(other)))
            buf[i:] = other[j:]
        elif kind == "insert":
            i = draw(st.integers(0, n))
            buf[i:i] = draw(st.binary(min_size=1, max_size=32))
        else:
            tag = draw(st.sampled_from(HOT_TAGS))
            pos = bytes(buf).find(tag)
            if pos < 0:
                continue
            if kind == "field":  # overwrite the value with a hostile one
                start = pos + 8
                hostile = draw(
                    st.sampled_from(
                        [
                            b"\x60\xea",  # 60000
                            b"\xff\xff",
                            b"\x00\x00",
                            b"\x01\x00",
                            b"nan\\inf\\-0",
                            b"1e308\\1e308\\1e308",
                            b"\xff\xff\xff\xff",
                        ]
                    )
                )
                buf[start : start + len(hostile)] = hostile
            else:  # "length": the element's length field claims something absurd
                for off in (4, 6, 8):  # implicit (4), explicit short (6), explicit long (8)
                    if pos + off + 4 <= len(buf):
                        claimed = draw(st.sampled_from([0xFFFFFFF0, 0x7FFFFFFF, 0, 1, 3]))
                        width = 2 if off == 6 else 4
                        buf[pos + off : pos + off + width] = claimed.to_bytes(4, "little")[:width]
                        break
    return bytes(buf)


def _peak_rss_bytes() -> int:
    ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return ru if sys.platform == "darwin" else ru * 1024


#: Outcomes of the DICOM fuzz run (printed at the end: ``pytest -s``).
OUTCOMES: Counter[str] = Counter()


def _load_everything(folder: Path) -> None:
    """Index ``folder`` and load every series; any non-domain exception fails the test."""
    try:
        index = index_folder(folder)
    except NeedlectError:
        OUTCOMES["folder refused"] += 1
        return
    OUTCOMES["files skipped"] += len(index.skipped)
    if not index.series:
        OUTCOMES["no series"] += 1
    for s in index.series:
        assert s.n_slices >= 1
        try:
            vol = load_series(s)
        except NeedlectError:
            OUTCOMES["series refused"] += 1
            continue
        OUTCOMES["series loaded"] += 1
        OUTCOMES["slices dropped"] += s.n_slices - vol.hu.shape[0]
        assert vol.hu.dtype == np.float32
        assert vol.hu.shape[1:] == (s.rows, s.columns)
        assert 1 <= vol.hu.shape[0] <= s.n_slices
        assert s.rows * s.columns * 4 <= MAX_PIXEL_BYTES_PER_FILE
        assert np.isfinite(vol.hu).all()
        assert np.isfinite(vol.slice_origins_mm).all()


@st.composite
def mutated_series(draw: st.DrawFn, seeds: dict[str, list[bytes]]) -> list[bytes]:
    name = draw(st.sampled_from(sorted(seeds)))
    files = list(seeds[name])
    other_name = draw(st.sampled_from(sorted(seeds)))
    for i in draw(st.sets(st.integers(0, len(files) - 1), min_size=1, max_size=len(files))):
        other = seeds[other_name][draw(st.integers(0, len(files) - 1))]
        files[i] = draw(mutations(files[i], other))
    return files


def test_fuzz_dicom_loader(seed_series: dict[str, list[bytes]]) -> None:
    baseline = _peak_rss_bytes()
    work = Path(tempfile.mkdtemp(prefix="needlect_fuzz_dicom_"))
    count = 0

    @FUZZ
    @given(data=st.data())
    def run(data: st.DataObject) -> None:
        nonlocal count
        files = data.draw(mutated_series(seed_series))
        folder = work / f"case{count}"
        count += 1
        folder.mkdir()
        for i, b in enumerate(files):
            (folder / f"f{i}.dcm").write_bytes(b)
        try:
            with warnings.catch_warnings():
                # pydicom warns about the non-conforming values it is fed; that is expected
                warnings.simplefilter("ignore")
                _load_everything(folder)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        assert _peak_rss_bytes() - baseline < MAX_RSS_GROWTH_BYTES

    try:
        run()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\nDICOM fuzz: {count} inputs; " + ", ".join(f"{k}: {v}" for k, v in OUTCOMES.items()))
    assert count >= min(EXAMPLES, 50)
    assert OUTCOMES["series loaded"] > 0 and OUTCOMES["files skipped"] > 0


def test_unmutated_seeds_load(seed_series: dict[str, list[bytes]], tmp_path: Path) -> None:
    """The fuzz seeds are valid (otherwise the fuzzing proves little): every syntax loads,
    without a warning but the lossy syntax's."""
    for name, files in seed_series.items():
        folder = tmp_path / name
        folder.mkdir()
        for i, b in enumerate(files):
            (folder / f"f{i}.dcm").write_bytes(b)
        index = index_folder(folder)
        assert len(index.series) == 1, (name, index.skipped)
        vol = load_series(index.series[0])
        assert vol.hu.shape == (4, 32, 36), name
        # no warnings, but the lossy 12-bit JPEG seed's that it is lossy
        lossy = [w for w in vol.warnings if "lossy-compressed" in w]
        assert len(lossy) == (name == "jpeg-12bit"), (name, vol.warnings)
        assert len(vol.warnings) == len(lossy), (name, vol.warnings)


# --------------------------------------------------------------------------- manifests
KEYS = [
    "kind", "description", "tolerance_mm", "tolerance_deg", "needle_bevel_deg",
    "needle_diameter_mm", "scan", "path", "series_uid", "series_number", "y_w_mm",
    "ideal_direction_ct", "commanded_d_mm", "phi_a_deg", "phi_b_deg", "label", "y_W_mm",
    "pathh", "",
]  # fmt: skip
PATHS = [
    "scan_00", "scan_01", "./scan_00", "scan_00/", "..", "../x", "/etc", "C:\\x", "\\\\srv\\x",
    "out_link", "in_link", "scan_00/../..", "", " ", "nope", "scan_00\x00", "ščan", ".",
    "loop", "loop/x", "x" * 300, "scan_00/" + "a/" * 50, "scan_00\n",
]  # fmt: skip


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_str(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


scalars = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1.0, 50.0, -1e9, 1e-300]),
    st.text(max_size=20),
    st.sampled_from(PATHS),
    st.sampled_from(["offset-sweep", "position-check", "posture-check"]),
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=8,
)
tables = st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=8), values, max_size=8)


@st.composite
def manifests(draw: st.DrawFn) -> str:
    top = draw(tables)
    top.pop("scan", None)
    if draw(st.booleans()):
        top["kind"] = draw(st.sampled_from(["offset-sweep", "position-check", "posture-check"]))
    lines = [f"{_toml_str(k)} = {_toml_value(v)}" for k, v in top.items()]
    for _ in range(draw(st.integers(0, 5))):
        scan = draw(tables)
        if draw(st.booleans()):
            scan["path"] = draw(st.sampled_from(PATHS))
        if draw(st.booleans()):
            scan["y_w_mm"] = draw(scalars)
        lines.append("[[scan]]")
        lines += [f"{_toml_str(k)} = {_toml_value(v)}" for k, v in scan.items()]
    return "\n".join(lines) + "\n"


VALID_MANIFEST = """\
kind = "offset-sweep"
description = "fuzz"

[[scan]]
path = "scan_00"
y_w_mm = 0.0
ideal_direction_ct = [0.0, 1.0, 0.0]

[[scan]]
path = "scan_01"
y_w_mm = 20.0

[[scan]]
series_uid = "1.2.3"
y_w_mm = 40.0
"""


@st.composite
def mutated_manifest(draw: st.DrawFn) -> bytes:
    text = bytearray(VALID_MANIFEST.encode())
    for _ in range(draw(st.integers(1, 6))):
        n = len(text)
        i = draw(st.integers(0, max(n - 1, 0)))
        kind = draw(st.sampled_from(["replace", "delete", "insert", "dup_line", "byte"]))
        if kind == "replace" and n:
            text[i] = draw(st.sampled_from(list(b"\"[]=.,#\n\\ 0nix-+e'{}")))
        elif kind == "delete" and n:
            del text[i : i + draw(st.integers(1, 20))]
        elif kind == "insert":
            text[i:i] = draw(st.text(max_size=12)).encode("utf-8", "surrogatepass")
        elif kind == "dup_line":
            lines = bytes(text).split(b"\n")
            j = draw(st.integers(0, len(lines) - 1))
            lines.insert(draw(st.integers(0, len(lines))), lines[j])
            text = bytearray(b"\n".join(lines))
        elif n:
            text[i] = draw(st.integers(0, 255))
    return bytes(text)


@pytest.fixture(scope="module")
def study_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A study folder with two scan folders, a symlink out of it, one inside it, a loop."""
    base = tmp_path_factory.mktemp("fuzz_study")
    root = base / "study"
    for d in ("scan_00", "scan_01"):
        (root / d).mkdir(parents=True)
    (base / "outside").mkdir()
    (root / "out_link").symlink_to(base / "outside", target_is_directory=True)
    (root / "in_link").symlink_to("scan_00", target_is_directory=True)
    (root / "loop").symlink_to("loop")
    return root


def _check_manifest(root: Path, raw: bytes) -> None:
    (root / "study.toml").write_bytes(raw)
    try:
        study = load_study(root)
    except NeedlectError:
        return
    assert isinstance(study, Study)
    real_root = root.resolve()
    for s in study.scans:
        if s.path is not None:
            target = (root / s.path).resolve()
            assert target == real_root or real_root in target.parents, s.path
            assert target.is_dir()
        for x in (s.y_w_mm, s.phi_a_deg, s.phi_b_deg, *(s.ideal_direction_ct or ())):
            assert x is None or math.isfinite(x)
        assert sum(v is not None for v in (s.path, s.series_uid, s.series_number)) == 1
    assert math.isfinite(study.tolerance_mm) and study.tolerance_mm > 0


@FUZZ
@given(text=manifests())
def test_fuzz_random_manifests(study_root: Path, text: str) -> None:
    _check_manifest(study_root, text.encode("utf-8", "surrogatepass"))


@FUZZ
@given(raw=mutated_manifest())
def test_fuzz_mutated_manifests(study_root: Path, raw: bytes) -> None:
    _check_manifest(study_root, raw)


@FUZZ
@given(raw=st.binary(max_size=300))
def test_fuzz_raw_bytes_manifest(study_root: Path, raw: bytes) -> None:
    _check_manifest(study_root, raw)


def test_valid_manifest_seed_parses(study_root: Path) -> None:
    (study_root / "study.toml").write_text(VALID_MANIFEST)
    study = load_study(study_root)
    assert [s.key for s in study.scans] == [
        "path = 'scan_00'",
        "path = 'scan_01'",
        "series_uid = '1.2.3'",
    ]


# --------------------------------------------------------------------------- regressions
def _rle_panic_file(tmp_path: Path) -> Path:
    """An RLE slice with a few flipped bits in its segments that makes pylibjpeg-rle panic."""
    files = write_ct_series(
        truth_volume(n=2, rows=32, cols=36),
        tmp_path / "rle",
        DicomWriteOptions(transfer_syntax=TRANSFER_SYNTAXES["rle"]),
    )
    data = files[0].read_bytes()
    rng = np.random.default_rng(0)
    from pydicom import dcmread as read

    for _ in range(2000):
        b = bytearray(data)
        for i in rng.integers(len(b) - 200, len(b), size=4):
            b[i] ^= 1 << int(rng.integers(8))
        try:
            ds = read(io.BytesIO(bytes(b)))
            ds.pixel_array_options(decoding_plugin="pylibjpeg")
            ds.pixel_array  # noqa: B018
        except Exception:
            continue
        except BaseException as exc:
            assert type(exc).__name__ == "PanicException"
            files[0].write_bytes(bytes(b))
            return files[0]
    pytest.skip("no panicking RLE input found (pylibjpeg-rle fixed?)")


@pytest.mark.filterwarnings("ignore")
def test_rust_decoder_panic_drops_the_slice(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Found by the long fuzz run: pyo3's PanicException is a BaseException, not an Exception.
    Whichever RLE decoder is used, the slice is dropped with a warning naming it."""
    import needlect.io.pixels as pixels

    victim = _rle_panic_file(tmp_path)
    for order in (pixels._SAFE_DECODERS, ("pylibjpeg",)):
        monkeypatch.setattr(pixels, "_SAFE_DECODERS", order)
        index = index_folder(victim.parent)
        try:
            vol = load_series(index.series[0])
        except NeedlectError:
            continue
        assert vol.hu.shape[0] <= 2
        if vol.hu.shape[0] == 1:
            assert any(str(victim) in w for w in vol.warnings), vol.warnings


def test_fuzz_raw_header_reader_agrees_with_pydicom(
    seed_series: dict[str, list[bytes]], tmp_path: Path
) -> None:
    """The header reader that bypasses pydicom for plain files (needlect.io.dicomraw) gives, on
    every mutated file, what reading it through pydicom gives: the same slices, series and skip
    reason.  (Where it is not sure, it leaves the file to pydicom; the count shows it is not
    simply always doing that.)"""
    from needlect.io.headers import _read_header

    plain = {k: v for k, v in seed_series.items() if k in ("explicit", "implicit")}
    path = tmp_path / "f.dcm"
    seen: Counter[str] = Counter()

    @FUZZ
    @given(data=st.data())
    def run(data: st.DataObject) -> None:
        name = data.draw(st.sampled_from(sorted(plain)))
        files = plain[name]
        i = data.draw(st.integers(0, len(files) - 1))
        other = seed_series[data.draw(st.sampled_from(sorted(seed_series)))][0]
        path.write_bytes(data.draw(mutations(files[i], other)))
        got = _read_header(str(path))
        want = _read_header(str(path), raw=False)
        assert got == want
        seen["usable" if want.skip is None else "skipped"] += 1

    run()
    assert seen["usable"] >= min(EXAMPLES, 50) // 10 and seen["skipped"] > 0


# --------------------------------------------------------------------------- hostile CLI runs
# Whole commands on hostile studies, each in a forked child of one runner
# (tests/helpers/hostile.py): every run must end with a documented exit code, no traceback,
# within the time limit and below a peak RSS bound far under what the attacks reached (3-8 GiB).
#: peak RSS (bytes) any hostile run may reach: a small study needs about 300 MiB
HOSTILE_RSS_BOUND_BYTES = 1 << 30
DOCUMENTED_EXITS = {0, 2, 3, 4}


def _assert_clean(outcomes: list[Any], exits: set[int] = DOCUMENTED_EXITS) -> None:
    for o in outcomes:
        info = o.describe()
        assert not o.timed_out, info
        assert o.returncode in exits, info
        assert "Traceback" not in o.stderr and "Traceback" not in o.stdout, info
        # numpy's own warnings (overflow, invalid value, empty slice) never reach the user
        assert "RuntimeWarning" not in o.stderr, info
        assert o.peak_rss_bytes < HOSTILE_RSS_BOUND_BYTES, info


def _tiny_study(root: Path, transfer_syntax: str = "1.2.840.10008.1.2.1") -> Path:
    from needlect.synth.study import StudyWriteOptions, write_study
    from needlect.synth.sweep import offset_sweep_plan

    plan = offset_sweep_plan(
        -10.08, rows=128, cols=128, pixel_mm=1.8, n_slices=8, y_w_mm=(0.0, 60.0, 120.0), seed=3
    )
    return write_study(plan, root, StudyWriteOptions(seed=3, transfer_syntax=transfer_syntax)).root


def _middle_file(study: Path) -> Path:
    files = sorted(p for p in (study / "scan_00").iterdir() if p.is_file())
    return files[len(files) // 2]


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _tiny_study(tmp_path_factory.mktemp("hostile") / "study")


#: Every numeric header field the two header readers (needlect.io.dicomraw's element walker and
#: pydicom, through needlect.io.slices.slices_from_header and _make_slice) use, and extreme values
#: for it.  Decimal strings (DS) and integer strings (IS) get extreme floats; the binary US/SS
#: fields cannot hold a float and get their extreme integers.
EXTREME_FLOATS = [
    "1e300",
    "-1e300",
    "1e-300",
    "1e308",
    "0",
    "-1e15",
    "nan",
    "inf",
    "-inf",
    "5e-324",
]
HEADER_FIELDS: dict[str, int] = {
    # DS
    "PixelSpacing": 2,
    "SliceThickness": 1,
    "RescaleSlope": 1,
    "RescaleIntercept": 1,
    "ImagePositionPatient": 3,
    "ImageOrientationPatient": 6,
    # IS
    "NumberOfFrames": 1,
    "SeriesNumber": 1,
    "InstanceNumber": 1,
}
INTEGER_FIELDS: dict[str, list[Any]] = {
    # US (PixelPaddingValue and PixelPaddingRangeLimit: US or SS by PixelRepresentation)
    "Rows": [0, 65535],
    "Columns": [0, 65535],
    "SamplesPerPixel": [0, 65535],
    "BitsAllocated": [0, 65535],
    "BitsStored": [0, 16],
    "PixelRepresentation": [1, 65535],
    "PixelPaddingValue": [0, 65535],
    "PixelPaddingRangeLimit": [0, 65535],
    # IS
    "NumberOfFrames": ["999999999999", "-1"],
    "SeriesNumber": ["999999999999", "-99999999999"],
    "InstanceNumber": ["999999999999"],
}


def test_the_fuzzed_header_fields_are_every_numeric_one_read() -> None:
    """The raw reader's numeric elements (DS, IS, US and US/SS) are all fuzzed above."""
    from needlect.io.dicomraw import AMBIGUOUS_US_SS, ELEMENTS

    numeric = {k for k, (_, vr) in ELEMENTS.items() if vr in ("DS", "IS", "US")}
    assert numeric | set(AMBIGUOUS_US_SS) == set(HEADER_FIELDS) | set(INTEGER_FIELDS)
    assert {k for k in numeric if ELEMENTS[k][1] in ("DS", "IS")} == set(HEADER_FIELDS)


def _edited_copy(src: Path, dest: Path, keyword: str, value: Any) -> Path:
    from pydicom import config

    shutil.copytree(src, dest)
    f = _middle_file(dest)
    ds = dcmread(f)
    modes = config.settings.reading_validation_mode, config.settings.writing_validation_mode
    config.settings.reading_validation_mode = config.IGNORE
    config.settings.writing_validation_mode = config.IGNORE
    # pydicom refuses some values in an IS ("nan", "1e300"): write a placeholder of the same
    # length, then put the text in its place in the file (explicit VR little endian)
    text = "\\".join(value) if isinstance(value, list) else str(value)
    text += " " * (len(text) % 2)
    raw = keyword in ("NumberOfFrames", "SeriesNumber", "InstanceNumber") and isinstance(value, str)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pydicom's "invalid value for VR DS: 'nan'"
            if keyword.startswith("PixelPadding"):  # US or SS: the bit pattern is the same
                ds.add_new(keyword, "US", value)
            else:
                setattr(ds, keyword, "7" * len(text) if raw else value)
            ds.save_as(f)
    finally:
        config.settings.reading_validation_mode, config.settings.writing_validation_mode = modes
    if raw:
        from pydicom.datadict import tag_for_keyword

        tag = tag_for_keyword(keyword)
        assert tag is not None
        element = (tag >> 16).to_bytes(2, "little") + (tag & 0xFFFF).to_bytes(2, "little") + b"IS"
        element += len(text).to_bytes(2, "little")
        data = f.read_bytes()
        at = data.index(element + b"7" * len(text))
        f.write_bytes(data[: at + 8] + text.encode("ascii") + data[at + 8 + len(text) :])
    return dest


def test_hostile_extreme_values_in_every_numeric_header_field(
    tiny_study: Path, tmp_path: Path
) -> None:
    commands: list[list[str]] = []
    k = 0
    for keyword, n in HEADER_FIELDS.items():
        for text in EXTREME_FLOATS:
            value = [text] * n if n > 1 else text
            if keyword == "ImageOrientationPatient":
                value = ["1", "0", "0", "0", text, "0"]
            study = _edited_copy(tiny_study, tmp_path / f"s{k}", keyword, value)
            commands.append(
                ["calibrate", str(study), "--out", str(tmp_path / f"o{k}"), "--jobs", "1"]
            )
            k += 1
    for keyword, values in INTEGER_FIELDS.items():
        for v in values:
            study = _edited_copy(tiny_study, tmp_path / f"s{k}", keyword, v)
            commands.append(
                ["calibrate", str(study), "--out", str(tmp_path / f"o{k}"), "--jobs", "1"]
            )
            k += 1
    outcomes = run_hostile(commands, tmp_path / "runs")
    _assert_clean(outcomes)
    by_value = dict(zip((c[1] for c in commands), outcomes, strict=True))
    # an absurd spacing or position on one slice is named, not silently used
    spacing = by_value[str(tmp_path / "s0")]  # PixelSpacing 1e300
    assert "PixelSpacing" in spacing.stdout + spacing.stderr, spacing.describe()


def _patch_codestream(f: Path, syntax: str) -> None:
    data = bytearray(f.read_bytes())
    if syntax == "jpeg-ls":
        at = data.find(b"\xff\xf7")  # SOF55: length, precision, rows, columns
        assert at > 0
        data[at + 5 : at + 9] = (40000).to_bytes(2, "big") * 2
    else:
        at = data.find(b"\xff\x4f\xff\x51")  # SOC SIZ: Lsiz, Rsiz, Xsiz, Ysiz
        assert at > 0
        data[at + 8 : at + 16] = (16384).to_bytes(4, "big") * 2
    f.write_bytes(bytes(data))


@pytest.mark.parametrize("syntax", ["jpeg-ls", "jpeg2000"])
def test_hostile_codestream_dimensions_disagreeing_with_the_header(
    tmp_path: Path, syntax: str
) -> None:
    study = _tiny_study(tmp_path / "study", TRANSFER_SYNTAXES[syntax])
    victim = _middle_file(study)
    _patch_codestream(victim, syntax)
    from needlect.io.codestream import codestream_size

    (outcome,) = run_hostile(
        [["calibrate", str(study), "--out", str(tmp_path / "out"), "--jobs", "1"]],
        tmp_path / "runs",
    )
    _assert_clean([outcome])
    assert outcome.returncode == 0, outcome.describe()
    assert "codestream is" in outcome.stdout + outcome.stderr, outcome.describe()
    assert codestream_size(
        b"\xff\xd8\xff\xf7\x00\x0b\x10\x00\x60\x00\x60\x01", "1.2.840.10008.1.2.4.80"
    ) == (96, 96)


def test_hostile_sparse_and_oversized_files(tiny_study: Path, tmp_path: Path) -> None:
    commands: list[list[str]] = []
    # a slice with a 4 GiB sparse tail
    tail = shutil.copytree(tiny_study, tmp_path / "tail")
    victim = _middle_file(tail)
    os.truncate(victim, victim.stat().st_size + (4 << 30))
    commands.append(["calibrate", str(tail), "--out", str(tmp_path / "o_tail"), "--jobs", "1"])
    # a 2 GiB sparse study.toml
    big = shutil.copytree(tiny_study, tmp_path / "big_manifest")
    os.truncate(big / "study.toml", 2 << 30)
    commands.append(["calibrate", str(big), "--out", str(tmp_path / "o_big")])
    # study.toml a FIFO, a folder, a link out of the study
    fifo = shutil.copytree(tiny_study, tmp_path / "fifo")
    (fifo / "study.toml").unlink()
    os.mkfifo(fifo / "study.toml")
    commands.append(["calibrate", str(fifo), "--out", str(tmp_path / "o_fifo")])
    folder = shutil.copytree(tiny_study, tmp_path / "folder")
    (folder / "study.toml").unlink()
    (folder / "study.toml").mkdir()
    commands.append(["calibrate", str(folder), "--out", str(tmp_path / "o_folder")])
    linked = shutil.copytree(tiny_study, tmp_path / "linked")
    outside = tmp_path / "outside.toml"
    shutil.move(linked / "study.toml", outside)
    (linked / "study.toml").symlink_to(outside)
    commands.append(["calibrate", str(linked), "--out", str(tmp_path / "o_linked")])
    # --check on a device that never ends
    commands.append(["calibrate", "--check", "/dev/zero"])
    outcomes = run_hostile(commands, tmp_path / "runs")
    _assert_clean(outcomes)
    t, b, fi, fo, li, z = outcomes
    assert t.returncode == 0 and "MiB of header" in t.stdout + t.stderr, t.describe()
    for o, words in (
        (b, "over the limit"),
        (fi, "FIFO"),
        (fo, "is a folder"),
        (li, "outside the study"),
        (z, "not a regular file"),
    ):
        assert o.returncode == 2 and words in o.stderr, o.describe()


def _deflate_bits(fields: list[tuple[int, int, bool]]) -> tuple[bytes, int]:
    """Pack ``(value, n_bits, is_huffman_code)`` in deflate's bit order (least significant bit
    first; a Huffman code most significant bit first): the bytes and the number of bits."""
    acc = n = 0
    for value, width, huffman in fields:
        if huffman:
            value = int(f"{value:0{width}b}"[::-1], 2)
        acc |= value << n
        n += width
    return acc.to_bytes((n + 7) // 8, "little"), n


#: a match of 258 bytes (length symbol 285) at distance 1, in deflate's fixed Huffman codes
_MATCH_258 = [(0xC5, 8, True), (0, 5, True)]


def _zeros_block(n_bytes: int) -> tuple[bytes, int]:
    """A final fixed-Huffman deflate block inflating to at least ``n_bytes`` zeros, written
    directly (deflating gigabytes would take seconds): a literal 0, then matches of 258 at
    distance 1, 8 of them to every 13 bytes.  Returns the block and its inflated size."""
    head, bits = _deflate_bits([(1, 1, False), (1, 2, False), (0x30, 8, True), *_MATCH_258])
    unit, unit_bits = _deflate_bits(_MATCH_258 * 8)
    assert (bits, unit_bits) == (24, 104)  # both end on a byte
    k = max(0, -(-(n_bytes - 259) // 2064))
    end_of_block, _ = _deflate_bits([(0, 7, True)])
    return head + unit * k + end_of_block, 259 + 2064 * k


def _deflate_bomb(f: Path, extra_bytes: int) -> None:
    """Make the deflated file ``f`` inflate to its dataset and ``extra_bytes`` zeros after it."""
    import zlib

    data = f.read_bytes()
    start = 144 + int.from_bytes(data[140:144], "little")  # past (0002,0000) and its group
    dataset = zlib.decompress(data[start:], -zlib.MAX_WBITS)
    c = zlib.compressobj(6, zlib.DEFLATED, -zlib.MAX_WBITS)
    head = c.compress(dataset) + c.flush(zlib.Z_SYNC_FLUSH)
    block, _ = _zeros_block(extra_bytes)
    f.write_bytes(data[:start] + head + block)


def test_zeros_block_inflates_to_what_it_says() -> None:
    import zlib

    block, n = _zeros_block(10_000)
    assert n >= 10_000
    assert zlib.decompress(block, -zlib.MAX_WBITS) == bytes(n)


def test_hostile_deflate_bombs(tmp_path: Path) -> None:
    """A deflated slice of a few MB that inflates to 1.5 GiB is skipped, from the inflated size
    its header allows (its pixels and 64 MiB of header), without holding what it inflates to;
    a scan made only of such slices is refused (exit 2) with the file and the limit named."""
    study = _tiny_study(tmp_path / "study", TRANSFER_SYNTAXES["deflate"])
    victim = _middle_file(study)
    _deflate_bomb(victim, 1536 << 20)
    whole = shutil.copytree(study, tmp_path / "whole_scan")
    for f in (whole / "scan_01").iterdir():
        if f.is_file():
            _deflate_bomb(f, 80 << 20)
    outcomes = run_hostile(
        [
            ["calibrate", str(study), "--out", str(tmp_path / "o1"), "--jobs", "1"],
            ["calibrate", str(whole), "--out", str(tmp_path / "o2"), "--jobs", "1"],
        ],
        tmp_path / "runs",
    )
    _assert_clean(outcomes)
    one, every = outcomes
    assert one.returncode == 0, one.describe()
    said = one.stdout + one.stderr
    assert victim.name in said and "inflates to more than" in said, one.describe()
    assert "MiB of header" in said, one.describe()
    assert every.returncode == 2, every.describe()
    assert "inflates to more than" in every.stderr and "scan_01" in every.stderr, every.describe()


def test_hostile_text_inputs(tiny_study: Path, tmp_path: Path) -> None:
    """Huge integers and deep nesting in study.toml and --robot; an empty scan list."""
    manifest = (tiny_study / "study.toml").read_text(encoding="utf-8")
    texts = {
        "digits": manifest.replace("y_w_mm = 0.0", "y_w_mm = " + "9" * 5000, 1),
        "long_int": manifest.replace("y_w_mm = 0.0", "y_w_mm = " + "9" * 200, 1),
        "nesting": manifest + "\ndescription2 = " + "[" * 50000 + "\n",
        "no_scans": 'kind = "offset-sweep"\nscan = []\n',
    }
    commands: list[list[str]] = []
    for name, text in texts.items():
        s = shutil.copytree(tiny_study, tmp_path / name)
        (s / "study.toml").write_text(text, encoding="utf-8")
        commands.append(["calibrate", str(s), "--out", str(tmp_path / f"o_{name}")])
    for name, text in (
        ("robot_digits", "l1_mm = " + "9" * 5000 + "\n"),
        ("robot_nest", "x = " + "[" * 50000),
    ):
        robot = tmp_path / f"{name}.toml"
        robot.write_text(text, encoding="utf-8")
        commands.append(
            [
                "compensate",
                "--theta-r",
                "-10",
                "--target-d",
                "0",
                "0",
                "0",
                "0",
                "0",
                "--robot",
                str(robot),
            ]
        )
    outcomes = run_hostile(commands, tmp_path / "runs")
    _assert_clean(outcomes, {2})
    assert "scan: is empty" in outcomes[3].stderr, outcomes[3].describe()


def test_hostile_result_files_for_check(tiny_study: Path, tmp_path: Path) -> None:
    import json

    study = shutil.copytree(tiny_study, tmp_path / "study")
    out = tmp_path / "out"
    (first,) = run_hostile(
        [["calibrate", str(study), "--out", str(out), "--jobs", "1"]], tmp_path / "r0"
    )
    assert first.returncode == 0, first.describe()
    good = json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    (study / "scan_00" / "link_out").symlink_to("/etc/passwd")

    def variant(name: str, edit: Any) -> list[str]:
        doc = json.loads(json.dumps(good))
        edit(doc)
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(doc) if not isinstance(doc, str) else doc, encoding="utf-8")
        return ["calibrate", "--check", str(p)]

    def add_input(rel: str) -> Any:
        return lambda d: d["provenance"]["input_xxh3_128"].update({rel: "0" * 32})

    escapes = [
        "/etc/shadow",
        "../../etc/shadow",
        "scan_00/../../x",
        "scan_00/link_out",
        "/dev/zero",
    ]
    commands = [variant(f"esc{i}", add_input(rel)) for i, rel in enumerate(escapes)]
    commands += [
        variant("abc", lambda d: d.update(theta_r_deg="abc")),
        variant("scans", lambda d: d.update(scans={"a": 1})),
        variant("options", lambda d: d["provenance"].update(options=[1, 2])),
        variant("options_str", lambda d: d["provenance"].update(options="subslice")),
        variant("method", lambda d: d["provenance"]["options"].update(method=["subslice"])),
        variant("exclude", lambda d: d["provenance"]["options"].update(exclude_outliers="no")),
        variant("root", lambda d: d["provenance"]["options"].update(study_root=5)),
        variant("digests", lambda d: d["provenance"].update(input_xxh3_128={"scan_00": [1]})),
        variant("big_int", lambda d: d.update(theta_r_deg=10**4000)),
        variant("scan_entries", lambda d: d.update(scans=["x", None, 3.5])),
    ]
    nested = tmp_path / "nested.json"
    nested.write_text("[" * 50000, encoding="utf-8")
    commands.append(["calibrate", "--check", str(nested)])
    digits = tmp_path / "digits.json"
    digits.write_text(
        '{"kind": "offset-sweep", "theta_r_deg": ' + "9" * 5000 + "}", encoding="utf-8"
    )
    commands.append(["calibrate", "--check", str(digits)])
    outcomes = run_hostile(commands, tmp_path / "runs")
    _assert_clean(outcomes, {2, 4})
    for o in outcomes[: len(escapes)]:
        assert o.returncode == 2 and "inside its study" in o.stderr, o.describe()
    # options of the wrong type are a malformed result, never replaced by the defaults
    wrong_options = outcomes[len(escapes) + 2 : len(escapes) + 7]
    for o, named in zip(
        wrong_options,
        ["provenance.options", "provenance.options", "method", "exclude_outliers", "study_root"],
        strict=True,
    ):
        assert o.returncode == 2 and named in o.stderr, o.describe()
        assert "REPRODUCES" not in o.stdout, o.describe()
