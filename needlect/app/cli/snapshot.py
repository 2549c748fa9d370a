"""``needlect snapshot``: a recording rendered headless with rerun's own viewer
(:mod:`needlect.outputs.snapshot`)."""

from __future__ import annotations

import argparse

from needlect.app.cli.common import HelpFormatter

EPILOG = """\
needs Vulkan (no X server): on a machine without a GPU, Mesa's software driver
(apt-get install mesa-vulkan-drivers).

exit codes:
  0    the PNG is written and no view reported an error
  2    the recording is missing or not an .rrd file, or an option is invalid
  5    the renderer is unavailable (no viewer binary, no Vulkan driver, the viewer crashed or
       timed out); the message names what is missing
  6    the PNG is written but some view reported an error (listed)
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed
"""


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "snapshot",
        help="Render a Rerun recording (e.g. from calibrate --rrd) to a PNG with rerun's own "
        "viewer, headless.",
        description="Render REC.rrd to OUT.png with rerun's own viewer running headless "
        "(loopback only) and report every view's errors.",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.set_defaults(_runner=run)
    p.add_argument("rrd", metavar="REC.rrd", help="the recording")
    p.add_argument("out_png", metavar="OUT.png", help="the picture to write (atomically)")
    p.add_argument("--width", type=int, default=1600, help="picture width in px (default 1600)")
    p.add_argument("--height", type=int, default=1000, help="picture height in px (default 1000)")
    p.add_argument(
        "--time-y-w-mm",
        type=float,
        default=None,
        metavar="Y",
        help="put the time cursor on this y_W (mm); default: the middle of the timeline",
    )
    p.add_argument(
        "--view",
        metavar="NAME",
        help="shoot only this view (its name or origin), shown alone: the picture is the view, "
        "--width x --height px (the viewer's window is larger by its top bar and time panel)",
    )
    p.add_argument(
        "--timeout", type=float, default=120.0, metavar="S", help="give up after S seconds"
    )


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from needlect.outputs import check_output_file
    from needlect.outputs.snapshot import ViewErrorsError, format_snapshot, render_snapshot

    check_output_file(Path(args.out_png), "OUT.png", inputs=[Path(args.rrd)])
    snap = render_snapshot(
        args.rrd,
        args.out_png,
        width=args.width,
        height=args.height,
        time_y_w_mm=args.time_y_w_mm,
        view=args.view,
        timeout_s=args.timeout,
    )
    print(format_snapshot(snap))
    if snap.errors:
        listed = "; ".join(f"view {name!r}: {r.summary}" for name, r in snap.errors)
        raise ViewErrorsError(f"{len(snap.errors)} view error(s) in {args.rrd}: {listed}")
    return 0
