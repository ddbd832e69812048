"""The recording as a user sees it: opened in the real Rerun viewer (headless, software
Vulkan), screenshot through the SDK's viewer client. Skips, saying why, where it cannot run."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("open3d")
cv2 = pytest.importorskip("cv2")

from tests.viz_fixture import make_run_dir
from viz.blueprint import BACKGROUND_3D, GRID_3D, chase_panel_box, views3d_box
from viz.recording import GT_COLOUR, PRED_COLOUR, write_recording
from viz.screenshot import (
    ViewerUnavailable,
    colour_pixels,
    drawn_share,
    panel_pixels,
    screenshot,
    software_vulkan_present,
)

#: The 3D panel a user opens must be mostly scene, not empty grid: the share of its pixels
#: that are neither background nor grid. This fixture gives 0.37 at frame 10 and the
#: synthetic demo 0.47 at frame 40 (1600x900); an empty grid gives 0.
MIN_DRAWN_SHARE = 0.25


def _shot(tmp_path, frame: int, size=(1280, 720)) -> np.ndarray:
    from viz.recording import _rerun_cli

    try:
        _rerun_cli()
    except FileNotFoundError:
        pytest.skip("the rerun viewer binary (rerun-sdk) is not installed")
    if not software_vulkan_present():
        pytest.skip("no Vulkan loader/driver (apt-get install libvulkan1 mesa-vulkan-drivers; "
                    "scripts/setup.sh does it)")
    run = make_run_dir(tmp_path, n_frames=20, size=(208, 64), native=(416, 128), yaw_drift=0.004)
    rrd = write_recording(run, out=tmp_path / "r.rrd")
    try:
        png = screenshot(rrd, tmp_path / "shot.png", frame=frame, size=size)
    except ViewerUnavailable as exc:
        if shutil.which("nvidia-smi") is None and "adapter" in str(exc).lower():
            pytest.skip(f"the headless viewer found no graphics adapter: {exc}")
        raise
    img = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    assert img.shape[:2] == (size[1], size[0])
    return img


def test_real_viewer_3d_panel_is_scene_not_empty_grid(tmp_path):
    """The chase view at frame 10 without touching the viewer: mostly scene (cloud, frustum,
    paths), and both trajectory colours in it."""
    img = _shot(tmp_path, frame=10)
    panel = panel_pixels(img, chase_panel_box(has_gt=True))
    share = drawn_share(panel, BACKGROUND_3D, GRID_3D)
    assert share >= MIN_DRAWN_SHARE, f"the 3D panel is {1 - share:.0%} empty grid"
    assert colour_pixels(panel, PRED_COLOUR) > 20  # the camera's frustum and path
    # Both paths in the 3D views (where the paths part, the top-down view keeps both in sight).
    views = panel_pixels(img, views3d_box(has_gt=True))
    assert colour_pixels(views, PRED_COLOUR) > 20 and colour_pixels(views, GT_COLOUR) > 20


def test_drawn_share_counts_grid_and_background_as_empty():
    """The metric itself: background with anti-aliased grid lines is 0, a drawn block counts."""
    b, g = np.array(BACKGROUND_3D, float), np.array(GRID_3D, float)
    panel = np.tile(b, (100, 200, 1))
    for i, alpha in zip(range(0, 200, 20), np.linspace(0.2, 1.0, 10)):
        panel[:, i] = b + alpha * (g - b)  # grid lines, blended as the viewer draws them
        panel[i // 2] = b + alpha * (g - b)
    assert drawn_share(panel.astype(np.uint8), BACKGROUND_3D, GRID_3D) == 0.0
    panel[:50, :100] = (128, 128, 128)  # a grey cloud over a quarter of it
    panel[60:70, :] = PRED_COLOUR
    share = drawn_share(panel.astype(np.uint8), BACKGROUND_3D, GRID_3D)
    assert abs(share - (0.25 + 0.1)) < 0.01
