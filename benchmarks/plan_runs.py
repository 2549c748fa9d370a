"""Synthetic calibrations with the real detector, for the sweep planner (``plan.py``).

Each run writes an offset sweep with ``needlect synth`` (11 scans, y_W 0-200 mm per 20 mm,
θ_r = -10.08°, 320 x 256 pixels of 0.8 mm, 16 slices, Gaussian slice profile, the body and its
clutter), calibrates it with ``needlect calibrate --json -`` (one worker), and calibrates the
first six and the last six of its scans as two six-scan sweeps (copies of those scan folders
under a manifest of their own).  Per calibration it keeps what the planner is measured against:
the number of scans, the slice-phase harmonics fitted, θ_r, its 95 % interval, and the residual
standard deviation ``sqrt(Σ r² / dof)`` with ``dof = n - 2 - harmonics``.

The runs are cached in a JSON file (``--cache``), one entry per (setting, seed), so that
``plan.py`` can be re-run without measuring again.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROWS, COLS, PIXEL_MM, SLICES = 256, 320, 0.8, 16
THETA_R_DEG = -10.08


@dataclass(frozen=True)
class Setting:
    """One synthetic protocol: slice thickness (= spacing), noise, pixel size."""

    thickness_mm: float
    noise_hu: float
    pixel_mm: float = PIXEL_MM

    @property
    def key(self) -> str:
        return f"t{self.thickness_mm:g}_n{self.noise_hu:g}_p{self.pixel_mm:g}"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _needlect(*args: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "needlect", *args],
        check=False,
        capture_output=True,
        text=True,
        env=_env(),
    )
    if out.returncode not in (0, 3):
        raise RuntimeError(f"needlect {' '.join(args)}: exit {out.returncode}\n{out.stderr}")
    return out.stdout


def _summary(cal: dict[str, Any]) -> dict[str, Any]:
    used = [s for s in cal["scans"] if s.get("used_in_fit")]
    harmonics = len(cal["slice_phase_correction"]["harmonics_mm"])
    n = len(used)
    dof = n - 2 - harmonics
    ss = sum(float(s["residual_mm"]) ** 2 for s in used)
    lo, hi = cal["theta_r_ci95_deg"]
    return {
        "n_used": n,
        "harmonics": harmonics,
        "dof": dof,
        "theta_r_deg": cal["theta_r_deg"],
        "half_width_deg": 0.5 * (hi - lo),
        "residual_sd_mm": math.sqrt(ss / dof) if dof > 0 else math.nan,
        "z_ct_se_mm": [s["z_ct_se_mm"] for s in used],
    }


def _subset(study: Path, scans: list[int], out: Path) -> None:
    out.mkdir()
    lines = ['kind = "offset-sweep"\n']
    for i in scans:
        name = f"scan_{i:02d}"
        shutil.copytree(study / name, out / name)
        lines.append(
            f'\n[[scan]]\npath = "{name}"\ny_w_mm = {20.0 * i}\n'
            "ideal_direction_ct = [0.0, 1.0, 0.0]\n"
        )
    (out / "study.toml").write_text("".join(lines))


def run_one(setting: Setting, seed: int, workdir: Path) -> list[dict[str, Any]]:
    """Synthesise one sweep, calibrate it whole and as its first and last six scans."""
    study = workdir / f"{setting.key}_s{seed}"
    _needlect(
        "synth",
        str(study),
        "--rows",
        str(ROWS),
        "--cols",
        str(COLS),
        "--pixel-mm",
        f"{setting.pixel_mm:g}",
        "--thickness-mm",
        f"{setting.thickness_mm:g}",
        "--slices",
        str(SLICES),
        "--noise-hu",
        f"{setting.noise_hu:g}",
        "--theta-r-deg",
        f"{THETA_R_DEG:g}",
        "--seed",
        str(seed),
        "--force",
    )
    results = []
    for name, scans in (("all", None), ("first6", list(range(6))), ("last6", list(range(5, 11)))):
        target = study
        if scans is not None:
            target = workdir / f"{study.name}_{name}"
            _subset(study, scans, target)
        cal = json.loads(
            _needlect(
                "calibrate", str(target), "--json", "-", "--jobs", "1", "--out", str(target / "o")
            )
        )
        results.append({"subset": name, **_summary(cal)})
        if scans is not None:
            shutil.rmtree(target)
    shutil.rmtree(study)
    return results


def measure(
    settings: list[Setting], seeds: list[int], cache: Path | None, log: bool = True
) -> dict[str, list[dict[str, Any]]]:
    """Every (setting, seed) measured (from ``cache`` where it is there); by setting key."""
    stored: dict[str, Any] = {}
    if cache is not None and cache.exists():
        stored = json.loads(cache.read_text())
    with tempfile.TemporaryDirectory(prefix="needlect-plan-") as tmp:
        for st in settings:
            for seed in seeds:
                key = f"{st.key}_s{seed}"
                if key in stored:
                    continue
                if log:
                    print(f"measuring {key} ...", file=sys.stderr, flush=True)
                stored[key] = run_one(st, seed, Path(tmp))
                if cache is not None:
                    cache.write_text(json.dumps(stored, indent=1))
    out: dict[str, list[dict[str, Any]]] = {}
    for st in settings:
        out[st.key] = [r for seed in seeds for r in stored[f"{st.key}_s{seed}"]]
    return out


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description="measure synthetic calibrations for the planner")
    p.add_argument("--cache", type=Path, required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    p.add_argument("--thickness", type=float, nargs="+", default=[1.0, 2.5, 5.0])
    p.add_argument("--noise", type=float, nargs="+", default=[20.0, 40.0])
    p.add_argument("--pixel", type=float, nargs="+", default=[PIXEL_MM])
    a = p.parse_args()
    sts = [Setting(t, n, px) for t in a.thickness for n in a.noise for px in a.pixel]
    res = measure(sts, a.seeds, a.cache)
    for k, rows in res.items():
        sds = [r["residual_sd_mm"] for r in rows if r["subset"] == "all"]
        print(k, " ".join(f"{v:.4f}" for v in sds))
