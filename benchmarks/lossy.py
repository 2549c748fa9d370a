"""What lossy compression of the CT images does to the measurement (prints a table).

A lab's images often come from a PACS that keeps them lossy-compressed (JPEG 2000 at 5-20:1 is
common); needlect reads them and warns (the series' ``lossy-compressed`` warning), and this
benchmark says how much the coding moves the results.  Offset sweeps of ``accuracy.py``
(11 scans each) are rendered once; every slice is then stored as a scanner stores it (whole HU
in int16, or for 12-bit JPEG unsigned with a 1024 offset), coded and decoded in memory by
imagecodecs at several settings, and the decoded volume is measured and fitted exactly as
``needlect calibrate`` does:

* HTJ2K with the irreversible 9/7 wavelet at OpenJPH's quantisation step ``q`` (the wavelet and
  quantiser of JPEG 2000's lossy mode; ``q=None`` is OpenJPH's default), of 16-bit samples;
* JPEG 2000 (OpenJPEG), irreversible, of a 12-bit codestream (unsigned, a 1024 offset, as a
  12-bit scanner stores the images; what PACS use) at a target PSNR;
* 12-bit JPEG Extended (DCT, 8x8 blocks) at libjpeg-turbo quality ``Q``;
* lossless (the reference: the same whole-HU storage without loss).

Columns: the compression ratio (stored bytes / coded bytes, over all slices), the HU RMS error
of the decoded images, then as ``accuracy.py``: |θ_r error| (sub-slice method), the per-scan
``z_ct_mm`` RMS error, worst direction and tip errors, and worst eq. 24 error against truth.

    .venv/bin/python benchmarks/lossy.py     # about 2 minutes on one core
"""

from __future__ import annotations

from needlect.workers import one_blas_thread

# as the needlect command does (cli.run), before anything loads numpy
one_blas_thread()

import sys
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from accuracy import DOWN, Case, render_options, sweep_plan

from needlect.calibrate import angle_error_deg, calibrate_sweep
from needlect.detect import NeedleMeasurement, measure_needle
from needlect.synth.render import render_volume
from needlect.volume import CTVolume

Codec = Callable[[np.ndarray], tuple[np.ndarray, int]]  # stored slice -> (decoded, coded bytes)


def _htj2k(q: float | None) -> Codec:
    import imagecodecs

    def run(stored: np.ndarray) -> tuple[np.ndarray, int]:
        coded = imagecodecs.htj2k_encode(stored, level=q, reversible=False)
        return np.asarray(imagecodecs.htj2k_decode(coded)), len(coded)

    return run


def _as_12bit(stored: np.ndarray) -> np.ndarray:
    """Whole HU as a 12-bit scanner stores them: unsigned, offset by 1024, at most 4095."""
    return np.clip(stored.astype(np.int32) + 1024, 0, 4095).astype(np.uint16)


def _from_12bit(decoded: np.ndarray) -> np.ndarray:
    return (np.asarray(decoded).astype(np.int32) - 1024).astype(np.int16)


def _jpeg12(quality: int) -> Codec:
    import imagecodecs

    def run(stored: np.ndarray) -> tuple[np.ndarray, int]:
        coded = imagecodecs.jpeg8_encode(_as_12bit(stored), level=quality, bitspersample=12)
        return _from_12bit(imagecodecs.jpeg8_decode(coded)), len(coded)

    return run


def _jpeg2000_12(psnr: float) -> Codec:
    """JPEG 2000, irreversible, of a 12-bit codestream (the samples unsigned with a 1024
    offset, as a 12-bit scanner stores them) at OpenJPEG's target PSNR (dB)."""
    import imagecodecs

    def run(stored: np.ndarray) -> tuple[np.ndarray, int]:
        coded = imagecodecs.jpeg2k_encode(
            # OpenJPEG takes the target PSNR as a float; imagecodecs' annotation says int
            _as_12bit(stored),
            level=psnr,  # type: ignore[arg-type]
            reversible=False,
            bitspersample=12,
        )
        return _from_12bit(imagecodecs.jpeg2k_decode(coded)), len(coded)

    return run


def _lossless(stored: np.ndarray) -> tuple[np.ndarray, int]:
    return stored, stored.nbytes


CODECS: list[tuple[str, Codec]] = [
    ("lossless (whole HU)", _lossless),
    ("HTJ2K q=default", _htj2k(None)),
    ("HTJ2K q=0.0002", _htj2k(0.0002)),
    ("HTJ2K q=0.0005", _htj2k(0.0005)),
    ("HTJ2K q=0.001", _htj2k(0.001)),
    ("HTJ2K q=0.002", _htj2k(0.002)),
    ("J2K-12 PSNR 60", _jpeg2000_12(60.0)),
    ("J2K-12 PSNR 50", _jpeg2000_12(50.0)),
    ("J2K-12 PSNR 45", _jpeg2000_12(45.0)),
    ("JPEG-12 Q=95", _jpeg12(95)),
    ("JPEG-12 Q=85", _jpeg12(85)),
    ("JPEG-12 Q=75", _jpeg12(75)),
]

CASES = [
    Case(-10.08, 1.0, 1.0, seed=1),
    Case(-15.0, 2.5, 2.5, seed=4),
    Case(15.0, 5.0, 5.0, seed=7),
]


def coded_volume(vol: CTVolume, codec: Codec) -> tuple[CTVolume, float, float]:
    """The volume stored as whole HU, coded and decoded slice by slice: the decoded volume, its
    coded bytes and the decoded images' squared HU error summed over the voxels."""
    stored = np.clip(np.rint(np.asarray(vol.hu)), -32768, 32767).astype(np.int16)
    out = np.empty(stored.shape, dtype=np.float32)
    n_bytes = 0
    for k in range(stored.shape[0]):
        decoded, size = codec(np.ascontiguousarray(stored[k]))
        out[k] = decoded
        n_bytes += size
    err2 = float(np.sum((out.astype(np.float64) - np.asarray(vol.hu, dtype=np.float64)) ** 2))
    return replace(vol, hu=out, integer_hu=True), float(n_bytes), err2


def main() -> int:
    t0 = time.time()
    head = (
        f"{'case':30s} {'coding':20s} {'ratio':>6s} {'HU rms':>6s} {'θ sub°':>7s} "
        f"{'z rms':>6s} {'dir max°':>8s} {'tip max':>7s} {'eq24 max':>8s}"
    )
    print(head + "\n" + "-" * len(head))
    for case in CASES:
        plan = sweep_plan(case)
        rendered = []
        for k, scan in enumerate(plan.scans):
            needle = scan.needles[0]
            vol = render_volume(scan.geometry, needle, plan.clutter, render_options(case, k))
            rendered.append((float(scan.manifest["y_w_mm"]), needle, vol))  # type: ignore[arg-type]
        label = case.label.replace(" σ=20", "")
        for name, codec in CODECS:
            y, z, z_err, dirs, tips, eq24 = [], [], [], [], [], []
            ms: list[NeedleMeasurement] = []
            stored_bytes = coded_bytes = err2 = n_vox = 0.0
            for y_w, needle, vol in rendered:
                coded, n_bytes, e2 = coded_volume(vol, codec)
                stored_bytes += 2.0 * vol.hu.size
                coded_bytes += n_bytes
                err2 += e2
                n_vox += vol.hu.size
                m = measure_needle(coded, ideal_direction=DOWN)
                ms.append(m)
                y.append(y_w)
                z.append(m.z_ct_mm)
                z_err.append(m.z_ct_mm - float(needle.midpoint_mm[2]))
                dirs.append(angle_error_deg(m.direction, needle.direction))
                tips.append(float(np.linalg.norm(m.tip_mm - needle.tip)))
                eq24.append(
                    abs(
                        angle_error_deg(m.direction, DOWN) - angle_error_deg(needle.direction, DOWN)
                    )
                )
            fit = calibrate_sweep(y, ms).fit
            assert fit is not None
            print(
                f"{label:30s} {name:20s} {stored_bytes / coded_bytes:6.1f} "
                f"{np.sqrt(err2 / n_vox):6.1f} {abs(fit.theta_r_deg - case.theta_r_deg):7.4f} "
                f"{np.sqrt(np.mean(np.square(z_err))):6.3f} {max(dirs):8.4f} {max(tips):7.2f} "
                f"{max(eq24):8.4f}",
                flush=True,
            )
    print(
        f"\n(the phantom's noise is σ = 20 HU; HU rms is the decoded images' error against the "
        f"rendered ones, rounding to whole HU included; {time.time() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
