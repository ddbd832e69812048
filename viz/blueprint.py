"""The default viewer layout of a vo-viz recording."""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

#: The error plots: entity under ``errors/``, view title (with its unit).
ERROR_PLOTS = (("position_m", "aligned position error (m)"),
               ("relative_translation_m", "step translation error (m)"),
               ("relative_rotation_deg", "step rotation error (deg)"))


def make_blueprint(has_images: bool, has_masks: bool, has_gt: bool, *,
                   start_frame: int | None = None, end_frame: int | None = None,
                   fps: float = 10.0,
                   eye: tuple[np.ndarray, np.ndarray] | None = None) -> rrb.Blueprint:
    """3D world (+ error plots below it) on the left; image, depth, its scale and the run summary
    on the right; the time panel on the ``frame`` timeline, playing the run in a loop at ``fps``.

    ``start_frame`` .. ``end_frame``: the time selection (frames with objects).
    ``eye``: (position, look target) of the 3D view's camera.
    """
    world = rrb.Spatial3DView(
        origin="world", name="world (orange: prediction, blue: ground truth)",
        # The frustum shows the image; depth and masks have their own views
        # (a depth image in 3D is drawn as a second cloud).
        contents=["+ $origin/**", "- $origin/camera/depth", "- $origin/camera/segmentation"],
        eye_controls=None if eye is None else rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital, position=[float(v) for v in eye[0]],
            look_target=[float(v) for v in eye[1]], eye_up=[0.0, -1.0, 0.0]),
    )
    left = world
    if has_gt:
        plots = [rrb.TimeSeriesView(origin=f"errors/{name}", name=title,
                                    plot_legend=rrb.PlotLegend(visible=False))
                 for name, title in ERROR_PLOTS]
        left = rrb.Vertical(world, rrb.Horizontal(*plots), row_shares=[3, 1])
    right: list = []
    if has_images or has_masks:
        contents = ["$origin/image"] + (["$origin/segmentation"] if has_masks else [])
        right.append(rrb.Spatial2DView(origin="world/camera", contents=contents,
                                       name="image" + (" + instances" if has_masks else "")))
    right.append(rrb.Spatial2DView(origin="world/camera", contents=["$origin/depth"],
                                   name="predicted depth"))
    right.append(rrb.Spatial2DView(origin="legend/depth", name="depth colour scale",
                                   visual_bounds=rrb.VisualBounds2D(x_range=[-20, 276],
                                                                    y_range=[-4, 40])))
    right.append(rrb.TextDocumentView(origin="run", name="run summary"))
    shares = ([2] if (has_images or has_masks) else []) + [2, 1, 4]
    # The 0.41 blueprint cannot place the time cursor: play the run in a loop at the
    # camera's rate instead of stopping at its end; the time selection marks the
    # frames worth a pause (the longest stretch with objects).
    time_panel = rrb.TimePanel(
        timeline="frame", play_state=rrb.components.PlayState.Playing,
        loop_mode=rrb.components.LoopMode.All, fps=fps, state=rrb.PanelState.Collapsed,
        time_selection=None if start_frame is None or end_frame is None
        else rr.encodings.AbsoluteTimeRange(int(start_frame), int(end_frame)))
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2]),
        rrb.BlueprintPanel(state=rrb.PanelState.Hidden),
        rrb.SelectionPanel(state=rrb.PanelState.Hidden),
        time_panel,
    )
