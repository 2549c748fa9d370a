"""What a scan's or a series' warnings say to a reader: which are informational, and how
repeated ones are told once.

A warning's text is what the JSON keeps (every entry, as produced); the terminal tables and the
review group and sort them here:

* :func:`is_informational`: a note that describes the data and is no problem in itself (a needle
  clipped at a 12-bit scanner's ceiling, a gantry-tilted stack, a series turned into the
  scanner's frame by its PatientPosition, a scout or screenshot left out of a series, slices
  whose thickness changes along the stack).  What such data does to a measurement, where it
  does something, is warned of by a warning of its own.
* :func:`group_gaps`: the one-per-gap warnings of a gapped stack (a series with 26 gaps gives 26
  of them) as one line per series.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

#: notes that describe the data and are no problem in themselves
_INFORMATIONAL = (
    # a needle at the clip of a 12-bit scanner's storage (3071 HU): the normal case for metal
    re.compile(r"\d+ needle voxels saturated at -?\d+ HU \(clipped\)"),
    # a gantry-tilted stack: the slice origins are used, so coordinates stay exact
    re.compile(r"gantry tilt of [\d.]+ deg \(.*coordinates in mm stay exact\)"),
    # a series acquired in a standard position other than HFS, turned into the scanner's frame
    re.compile(r"the series was acquired .* \(PatientPosition [A-Z]+\): its coordinates are "),
    # a stack reconstructed in parts of different thickness (a head's base and its top)
    re.compile(r"slice thickness changes along the stack: .*"),
)


#: how :func:`needlect.io.series.assemble`'s caller tells the files it left out of a series
_SKIPPED_OF_SERIES = re.compile(r"skipped \d+ file\(s\) of this series: (?P<listing>[^(]+) \(")
#: files a series may hold that are rightly left out of its volume: no problem in themselves
_BENIGN_IN_SERIES = re.compile(
    r"\d+ (?:localizer/scout image|derived secondary image, e\.g\. a reformat or screenshot)"
)


def _only_benign_skipped(text: str) -> bool:
    """Whether ``text`` is a series' skipped files and every one of them is a scout or a derived
    image (a screenshot), which a console puts into a series and which are no slices of it."""
    m = _SKIPPED_OF_SERIES.match(text)
    return m is not None and all(
        _BENIGN_IN_SERIES.fullmatch(part) for part in m["listing"].split("; ")
    )


def is_informational(text: str) -> bool:
    """Whether a warning's text is an informational note (see the module docstring)."""
    return any(p.match(text) for p in _INFORMATIONAL) or _only_benign_skipped(text)


def without_file_names(text: str) -> str:
    """A note on a series' skipped scouts without the files' names (which differ in every
    scan, so that the scans' notes are told once); the JSON's warnings keep them."""
    m = _SKIPPED_OF_SERIES.match(text)
    if m is None or not _only_benign_skipped(text):
        return text
    return text[: m.end() - 2]


def split_notes(texts: Sequence[str]) -> tuple[list[str], list[str]]:
    """``texts`` as (warnings, informational notes), each in its order."""
    warnings = [t for t in texts if not is_informational(t)]
    notes = [t for t in texts if is_informational(t)]
    return warnings, notes


#: one gap's warning as :func:`needlect.io.series.assemble` writes it
_GAP = re.compile(
    r"gap of (?P<gap>[\d.]+) mm between slices at (?P<a>-?[\d.]+) and (?P<b>-?[\d.]+) mm along "
    r"the normal \(spacing (?P<spacing>[\d.]+) mm, about (?P<missing>\d+) slice\(s\) missing\)"
)


def _span(values: Sequence[str]) -> str:
    """``lo`` when every value is the same number, else ``lo–hi`` (as written)."""
    lo, hi = min(values, key=float), max(values, key=float)
    return lo if float(lo) == float(hi) else f"{lo}–{hi}"


def group_gaps(texts: Sequence[str]) -> list[str]:
    """``texts`` with two or more gap warnings of one spacing told once, where the first of them
    stands: ``gaps of 4.00–7.00 mm between 26 pairs of slices (spacing 1.25 mm, about 2–5
    slice(s) missing at each; ...)``, without their places (the same in every scan of a sweep
    scanned alike, so that the scans' lines are one); every other text as it is, in its
    order."""
    gaps: dict[str, list[re.Match[str]]] = {}
    for t in texts:
        if (m := _GAP.fullmatch(t)) is not None:
            gaps.setdefault(m["spacing"], []).append(m)
    out: list[str] = []
    told: set[str] = set()
    for t in texts:
        m = _GAP.fullmatch(t)
        if m is None or len(group := gaps[m["spacing"]]) == 1:
            out.append(t)
            continue
        if m["spacing"] in told:
            continue
        told.add(m["spacing"])
        out.append(
            f"gaps of {_span([g['gap'] for g in group])} mm between {len(group)} pairs of "
            f"slices (spacing {m['spacing']} mm, about {_span([g['missing'] for g in group])} "
            "slice(s) missing at each; the JSON's warnings place each gap)"
        )
    return out
