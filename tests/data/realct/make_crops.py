"""Make the real-CT crops in this folder from the archives of ../shared/realct/ (run once).

Each crop is a few consecutive slices of one real series with a window of rows and columns
cut out: the files keep every header the scanner wrote except Rows, Columns and
ImagePositionPatient (moved to the window's first pixel), and the pixels are the stored
integers of that window, unchanged.  The Philips Ingenuity CT head phantom series and the GE
HiSpeed Dual human head series are from dcm_qa_ct (BSD 2-Clause, see LICENSE here).

    .venv/bin/python tests/data/realct/make_crops.py /path/to/extracted/realct
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pydicom

HERE = Path(__file__).parent

#: crop name -> (series folder, first slice, slices, first row, rows, first column, columns)
CROPS = {
    "philips-head-bone-1mm-crop": ("philips-head-bone-1mm", 15, 10, 80, 112, 209, 96),
    "philips-head-tilt16.5-crop": ("philips-head-tilt16.5", 26, 8, 24, 64, 224, 64),
    # the skull's posterior table, where the 1 mm series' tips in bone end
    "philips-head-bone-1mm-table-crop": ("philips-head-bone-1mm", 16, 8, 264, 96, 213, 72),
    # the 2.5 mm tilted series' skull, with air inside, where a random sweep's tip ends in it
    "philips-head-tilt16.5-skull-crop": ("philips-head-tilt16.5", 22, 12, 60, 120, 316, 80),
    # the 2.5 mm tilted series' air over the skull, where a random sweep's needle has its root
    "philips-head-tilt16.5-root-crop": ("philips-head-tilt16.5", 32, 12, 0, 80, 170, 64),
    # the 1 mm series' skull under a needle along the slices, from the air above the head to
    # its tip in the skull's air inside, where a random sweep's scan lost 0.5 mm of depth
    "philips-head-bone-1mm-skull-crop": ("philips-head-bone-1mm", 19, 10, 0, 250, 174, 48),
    # the 1 mm series' skull vertex under an 18 G needle along the slices, from the air above
    # the head to its tip inside, whose three middle columns clip and whose flanks are weak
    "philips-head-bone-1mm-vertex-crop": ("philips-head-bone-1mm", 9, 10, 60, 300, 263, 48),
    # the GE head's 4 mm slices at 18.5° tilt where the tips-in-bone row's last tip ends
    "ge-head-tilt18.5-bone-crop": ("ge-head-tilt18.5-uneven", 3, 11, 0, 105, 176, 70),
}


def crop(src: Path, dst: Path, first: int, n: int, r0: int, nr: int, c0: int, nc: int) -> None:
    files = sorted(src.iterdir(), key=lambda f: float(pydicom.dcmread(f).SliceLocation))
    dst.mkdir(parents=True, exist_ok=True)
    for f in files[first : first + n]:
        ds = pydicom.dcmread(f)
        arr = ds.pixel_array[r0 : r0 + nr, c0 : c0 + nc]
        iop = np.array([float(v) for v in ds.ImageOrientationPatient])
        sr, sc = (float(v) for v in ds.PixelSpacing)
        ipp = np.array([float(v) for v in ds.ImagePositionPatient])
        ipp = ipp + r0 * sr * iop[3:] + c0 * sc * iop[:3]
        ds.ImagePositionPatient = [f"{v:.6f}".rstrip("0").rstrip(".") for v in ipp]
        ds.Rows, ds.Columns = nr, nc
        ds.PixelData = np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<")).tobytes()
        ds.save_as(dst / f.name, enforce_file_format=True)


def main() -> None:
    root = Path(sys.argv[1])
    for name, (series, first, n, r0, nr, c0, nc) in CROPS.items():
        crop(root / series, HERE / name, first, n, r0, nr, c0, nc)


if __name__ == "__main__":
    main()
