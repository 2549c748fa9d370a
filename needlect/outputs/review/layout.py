"""The layout a calibration's and a verification's recording open on (their blueprint).

Three columns, left to right::

    +----------------------+---------+----------------+
    | 3-D CT view          | chosen  | Summary        |
    |                      | slices, |  (the whole    |
    +----------------------+ two a   |   height: its  |
    | plots over the scans | row     |   table of the |
    +----------------------+---------+   scans fits)  |

The summary has the whole height, so that at the default snapshot size (1600x1000) its table
of an eleven-scan sweep and the fit below it are not cut off; the thumbnails of the chosen
slices are named by the scans' numbers in that table (``#1``, ``#2``, ...), short enough to
stay whole in a small window.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import rerun.blueprint as rrb

    from needlect.outputs.review.scans import ScanInfo

#: widths of the three columns (3-D and plots, slices, summary)
COLUMN_SHARES = (3.7, 2.4, 3.9)
#: heights of the 3-D view and the plots under it
LEFT_ROW_SHARES = (3.0, 2.0)
#: thumbnails of the chosen slices per row
SLICE_GRID_COLUMNS = 2


def ct_eye(infos: Sequence[ScanInfo]) -> rrb.EyeControls3D | None:
    """The 3-D view's camera: from the feet, on every scan's needle (``None`` without one)."""
    import numpy as np
    import rerun.blueprint as rrb

    from needlect.outputs.review.imaging import CROP_MARGIN_MM

    ends = [np.reshape(i.ends_mm, (2, 3)) for i in infos if i.ends_mm is not None]
    if not ends:
        return None
    pts = np.vstack(ends)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    target = 0.5 * (lo + hi)
    # far enough to hold every scan's needle and some of its surroundings
    distance = 1.4 * (float(np.linalg.norm(hi - lo)) + CROP_MARGIN_MM)
    # from the feet, anterior up, patient's left on the right: the radiological view of an
    # axial slice, so a sweep's needles stand side by side; a slight tilt shows depth
    view_dir = np.array([0.15, -0.3, -1.0])
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital,
        position=target + distance * view_dir / np.linalg.norm(view_dir),
        look_target=target,
        eye_up=[0.0, -1.0, 0.0],
    )


def slice_title(info: ScanInfo) -> str:
    """A thumbnail's title: the scan's number in the summary's table and the slice shown."""
    title = f"#{info.index + 1}: slice {info.slice_index}"
    return title if info.measured else title + ", no needle"


def slice_views(infos: Sequence[ScanInfo]) -> list[rrb.View]:
    """A 2-D view of each scan's chosen slice, zoomed to its needle (its ``bounds_px``)."""
    import rerun.blueprint as rrb

    views: list[rrb.View] = []
    for info in infos:
        if not info.has_slice:
            continue
        bounds = None
        if info.bounds_px is not None:
            bounds = rrb.VisualBounds2D(x_range=info.bounds_px[0], y_range=info.bounds_px[1])
        views.append(
            rrb.Spatial2DView(
                origin=f"slices/{info.name}", name=slice_title(info), visual_bounds=bounds
            )
        )
    return views


def review_blueprint(
    view3d: rrb.View,
    plots: rrb.Container | rrb.View | None,
    slices: Sequence[rrb.View],
    timeline: str,
) -> rrb.Blueprint:
    """The blueprint: the 3-D view over the ``plots``, the ``slices`` in a grid two a row, the
    summary (``summary``, a TextDocument) over the whole height; panels collapsed, the time
    cursor on ``timeline``, paused."""
    import rerun.blueprint as rrb

    left: rrb.Container | rrb.View = view3d
    if plots is not None:
        left = rrb.Vertical(view3d, plots, row_shares=list(LEFT_ROW_SHARES))
    summary = rrb.TextDocumentView(origin="summary", name="Summary")
    columns: list[rrb.Container | rrb.View] = [left]
    shares = [COLUMN_SHARES[0]]
    if slices:
        columns.append(rrb.Grid(*slices, grid_columns=SLICE_GRID_COLUMNS, name="chosen slices"))
        shares.append(COLUMN_SHARES[1])
    columns.append(summary)
    shares.append(COLUMN_SHARES[2])
    return rrb.Blueprint(
        rrb.Horizontal(*columns, column_shares=shares),
        rrb.TimePanel(timeline=timeline, state="collapsed", play_state="paused"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        auto_layout=False,
        auto_views=False,
    )
