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
from viz.recording import GT_COLOUR, PRED_COLOUR, write_recording
from viz.screenshot import ViewerUnavailable, screenshot, software_vulkan_present


def _near(img_rgb: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> int:
    return int((np.abs(img_rgb.astype(int) - np.array(colour)).max(axis=2) < tol).sum())


def test_real_viewer_screenshot(tmp_path):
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
        png = screenshot(rrd, tmp_path / "shot.png", frame=10, size=(1280, 720))
    except ViewerUnavailable as exc:
        if shutil.which("nvidia-smi") is None and "adapter" in str(exc).lower():
            pytest.skip(f"the headless viewer found no graphics adapter: {exc}")
        raise
    img = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    assert img.shape[:2] == (720, 1280)
    h, w = img.shape[:2]
    world = img[40:int(0.7 * h), : int(0.58 * w)]  # the 3D view: top left of the layout
    assert world.std() > 10  # something was drawn, not an empty or welcome screen
    assert _near(world, PRED_COLOUR) > 20 and _near(world, GT_COLOUR) > 20  # both trajectories
