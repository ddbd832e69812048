"""The default viewer layout of a vo-viz recording."""

from __future__ import annotations

import rerun.blueprint as rrb


def make_blueprint(has_images: bool, has_masks: bool, has_gt: bool) -> rrb.Blueprint:
    """3D world view on the left; input/segmentation, depth and the error plot on the right."""
    right: list = []
    if has_images or has_masks:
        contents = ["$origin/image"] + (["$origin/segmentation"] if has_masks else [])
        right.append(rrb.Spatial2DView(origin="world/camera", contents=contents,
                                       name="image" + (" + instances" if has_masks else "")))
    right.append(rrb.Spatial2DView(origin="world/camera", contents=["$origin/depth"],
                                   name="predicted depth"))
    if has_gt:
        right.append(rrb.TimeSeriesView(origin="errors", name="trajectory error vs GT"))
    world = rrb.Spatial3DView(
        origin="world", name="world",
        # Images are shown in their own views; in 3D they would hide the cloud.
        contents=["+ $origin/**", "- $origin/camera/image", "- $origin/camera/depth",
                  "- $origin/camera/segmentation"],
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, rrb.Vertical(*right), column_shares=[3, 2]),
        collapse_panels=False,
    )
