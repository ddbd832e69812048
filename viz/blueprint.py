"""The default viewer layout of a vo-viz recording.

Left: a chase view (3D, following the camera as the time cursor moves) beside a
top-down view of the whole run, the error plots under them. Right: the image
with the masks and object arrows on it, the depth blended over the image, the
depth's colour scale and the run summary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

#: The error plots: entity under ``errors/``, view title (with its unit).
ERROR_PLOTS = (("position_m", "aligned position error (m)"),
               ("relative_translation_m", "step translation error (m)"),
               ("relative_rotation_deg", "step rotation error (deg)"))

#: The entity the chase view's origin sits on: the camera's position and heading (levelled).
CHASE_ENTITY = "world/chase"
#: Solid backgrounds and grid colour of the 3D views, so a test can tell drawn pixels from empty ones.
BACKGROUND_3D = (22, 26, 40)
GRID_3D = (70, 78, 100)

# Layout shares (also read by tests that locate the 3D panel in a screenshot).
COLUMN_SHARES = (3, 2)  # left (3D views + plots) : right (images, summary)
LEFT_ROW_SHARES = (3, 1)  # 3D views : error plots
VIEW3D_SHARES = (2, 1)  # chase view : top-down view

#: Views that draw 2D content under the camera's pinhole; the 3D views leave them out
#: (a depth image in 3D is drawn as a second cloud; masks and arrows have the image views).
_IMAGE_ONLY = ("/world/camera/depth", "/world/camera/segmentation", "/world/camera/objects")


@dataclass(frozen=True)
class Eye:
    """An eye of a 3D view: position, look target and up, in the view's origin frame."""

    position: np.ndarray
    target: np.ndarray
    up: tuple[float, float, float] = (0.0, -1.0, 0.0)  # RDF: up is -y

    def controls(self) -> rrb.EyeControls3D:
        return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital,
                                 position=[float(v) for v in self.position],
                                 look_target=[float(v) for v in self.target],
                                 eye_up=[float(v) for v in self.up])


def chase_panel_box(has_gt: bool) -> tuple[float, float, float, float]:
    """The chase view's box as fractions of the viewer (x0, y0, x1, y1), title bars included."""
    x1 = COLUMN_SHARES[0] / sum(COLUMN_SHARES) * VIEW3D_SHARES[0] / sum(VIEW3D_SHARES)
    y1 = LEFT_ROW_SHARES[0] / sum(LEFT_ROW_SHARES) if has_gt else 1.0
    return 0.0, 0.0, x1, y1


def views3d_box(has_gt: bool) -> tuple[float, float, float, float]:
    """Both 3D views together (chase and top-down), as :func:`chase_panel_box` gives one."""
    y1 = LEFT_ROW_SHARES[0] / sum(LEFT_ROW_SHARES) if has_gt else 1.0
    return 0.0, 0.0, COLUMN_SHARES[0] / sum(COLUMN_SHARES), y1


def _views_3d(chase: Eye | None, overview: Eye | None) -> rrb.Horizontal:
    contents = ["+ /world/**", *(f"- {p}" for p in _IMAGE_ONLY), f"- /{CHASE_ENTITY}"]
    style = {"background": rrb.Background(kind=rrb.components.BackgroundKind.SolidColor,
                                          color=BACKGROUND_3D),
             "line_grid": rrb.LineGrid3D(visible=True, color=GRID_3D)}
    follow = rrb.Spatial3DView(
        origin=CHASE_ENTITY, contents=contents, name="following the camera (orange: "
        "prediction, blue: ground truth)", **style,
        eye_controls=None if chase is None else chase.controls())
    top = rrb.Spatial3DView(origin="world", contents=contents, name="the whole run, from above",
                            **style, eye_controls=None if overview is None else overview.controls())
    return rrb.Horizontal(follow, top, column_shares=list(VIEW3D_SHARES))


def _image_views(has_images: bool, has_masks: bool) -> tuple[list, list[float]]:
    views, shares = [], []
    if has_images or has_masks:
        on_image = ["$origin/image", "$origin/objects"] + (["$origin/segmentation"] if has_masks else [])
        views.append(rrb.Spatial2DView(origin="world/camera", contents=on_image,
                                       name="image" + (", instances" if has_masks else "")
                                       + " and object arrows"))
        shares.append(2)
    # Over the image the depth (drawn below it) shows through the half-transparent image.
    views.append(rrb.Spatial2DView(
        origin="world/camera", contents=["$origin/depth", "$origin/image"],
        name="predicted depth" + (" blended over the image" if has_images else ""),
        defaults=[rr.EncodedImage.from_fields(opacity=0.45)] if has_images else None))
    shares.append(2)
    views.append(rrb.Spatial2DView(origin="legend/depth", name="depth colour scale",
                                   visual_bounds=rrb.VisualBounds2D(x_range=[-20, 276],
                                                                    y_range=[-4, 40])))
    views.append(rrb.TextDocumentView(origin="run", name="run summary"))
    return views, shares + [1, 4]


def _time_panel(start_frame: int | None, end_frame: int | None, fps: float) -> rrb.TimePanel:
    # The 0.41 blueprint cannot place the time cursor: play the run in a loop at the
    # camera's rate instead of stopping at its end; the time selection marks the
    # frames worth a pause (the longest stretch with objects).
    return rrb.TimePanel(
        timeline="frame", play_state=rrb.components.PlayState.Playing,
        loop_mode=rrb.components.LoopMode.All, fps=fps, state=rrb.PanelState.Collapsed,
        time_selection=None if start_frame is None or end_frame is None
        else rr.encodings.AbsoluteTimeRange(int(start_frame), int(end_frame)))


def make_blueprint(has_images: bool, has_masks: bool, has_gt: bool, *,
                   start_frame: int | None = None, end_frame: int | None = None,
                   fps: float = 10.0, chase: Eye | None = None,
                   overview: Eye | None = None) -> rrb.Blueprint:
    """The chase and top-down 3D views (+ error plots below them) on the left; the image with
    masks and arrows, the depth over the image, its scale and the run summary on the right;
    the time panel on the ``frame`` timeline, playing the run in a loop at ``fps``.

    ``start_frame`` .. ``end_frame``: the time selection (frames with objects).
    ``chase``: the eye of the view that follows the camera, in :data:`CHASE_ENTITY`'s frame;
    ``overview``: the eye of the top-down view, in the world frame.
    """
    left = _views_3d(chase, overview)
    if has_gt:
        plots = [rrb.TimeSeriesView(origin=f"errors/{name}", name=title,
                                    plot_legend=rrb.PlotLegend(visible=False))
                 for name, title in ERROR_PLOTS]
        left = rrb.Vertical(left, rrb.Horizontal(*plots), row_shares=list(LEFT_ROW_SHARES))
    right, shares = _image_views(has_images, has_masks)
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*right, row_shares=shares),
                       column_shares=list(COLUMN_SHARES)),
        rrb.BlueprintPanel(state=rrb.PanelState.Hidden),
        rrb.SelectionPanel(state=rrb.PanelState.Hidden),
        _time_panel(start_frame, end_frame, fps),
    )
