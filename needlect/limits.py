"""Every limit needlect puts on its input, in one place (docs/hardening.md lists them).

Each is checked where the input is read, and a value beyond it is answered with a message that
names the file (or option) and the limit, never with a traceback, a hang or unbounded memory.
The limits are far beyond what a CT scanner, a robot or a result file produces; they exist so
that a few hostile bytes cannot make needlect compute or allocate without bound.
"""

from __future__ import annotations

# ----------------------------------------------------------------------------- DICOM headers
#: Largest pixel data (rows x columns x frames x bytes per sample) a single file may claim in its
#: header; bigger files are skipped before any memory is allocated (a 512x512x16-bit slice is
#: 0.5 MiB, an Enhanced CT of 2000 such frames 1 GiB).
MAX_PIXEL_BYTES_PER_FILE: int = 1 << 30
#: Largest series (slices x rows x columns) the loader assembles (4 GiB as float32).
MAX_VOLUME_VOXELS: int = 1 << 30
#: Smallest and largest PixelSpacing (mm) of an image a slice is used with.  Clinical CT is
#: 0.2-1.5 mm and micro-CT reaches 0.05 mm; the detector's work grows with the needle's width
#: in pixels, so a spacing of 0.001 mm would make a 1 mm needle a thousand pixels wide.
MIN_PIXEL_SPACING_MM = 0.05
MAX_PIXEL_SPACING_MM = 10.0
#: Largest SliceThickness (mm); 0 or less means "not given", as before.
MAX_SLICE_THICKNESS_MM = 100.0
#: Largest |coordinate| of ImagePositionPatient (mm): 10 m, beyond any table travel.
MAX_ABS_POSITION_MM = 10_000.0
#: Largest |RescaleSlope| and smallest nonzero one, and the largest |RescaleIntercept| (HU):
#: HU stay finite in float32 for any stored value.
MAX_ABS_RESCALE_SLOPE = 1000.0
MIN_ABS_RESCALE_SLOPE = 1e-6
MAX_ABS_RESCALE_INTERCEPT = 1e6

# ----------------------------------------------------------------------------- file sizes
#: Largest ``study.toml``, robot description and ``--check`` result file (bytes) read.
MAX_MANIFEST_BYTES = 1 << 20  # 1 MiB
MAX_ROBOT_BYTES = 1 << 20
MAX_RESULT_BYTES = 64 << 20  # 64 MiB: a result lists every input file's digest
#: Largest |value| of a robot description's numbers (mm or degrees).
MAX_ABS_ROBOT_VALUE = 1e6
#: Deepest nesting of arrays and tables accepted in a TOML or JSON input (a manifest has 2).
MAX_NESTING_DEPTH = 32
#: Longest number (characters) accepted in a TOML input: no integer needs more.
MAX_NUMBER_CHARS = 64
#: How much larger than its pixel data (uncompressed) a DICOM file may be: its header, private
#: tags and any padding; a larger file is skipped from its size alone (bytes).
MAX_DICOM_HEADER_BYTES = 64 << 20
#: A single-frame uncompressed file is read whole once (its pixels and its digest from the
#: same bytes) only when at most this much follows its pixels; else its pixels are read alone
#: and its digest is streamed (bytes).
MAX_DICOM_TRAILING_BYTES = 1 << 20

# ----------------------------------------------------------------------------- workers
#: Memory (bytes) a worker process is counted with when ``--jobs`` is capped by the machine's
#: memory: a scan of 512x512x80 in float32 and the detector's arrays beside it.
WORKER_MEMORY_BYTES = 768 << 20
