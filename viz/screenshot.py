"""A screenshot of a recording as the real Rerun viewer shows it, without a screen.

The viewer of rerun-sdk runs headless (``rerun --headless``: an offscreen
harness, no window, no X server) and is driven through the SDK's viewer client
(:class:`rerun.experimental.ViewerClient`): open the file, move the time
cursor, save a screenshot. It needs a Vulkan adapter; on a machine without a
GPU, Mesa's software one (Debian ``mesa-vulkan-drivers`` + ``libvulkan1``,
which ``scripts/setup.sh`` installs).

    python -m viz.screenshot RUN/recording.rrd out.png --frame 40 --size 1600x900
"""

from __future__ import annotations

import argparse
import glob
import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .recording import _rerun_cli, stop_process


class ViewerUnavailable(RuntimeError):
    """The headless viewer cannot run here (no Vulkan adapter, no viewer binary)."""


def software_vulkan_present() -> bool:
    """True when a Vulkan loader and at least one ICD (e.g. Mesa's lavapipe) are installed."""
    loader = any(glob.glob(p) for p in ("/usr/lib/*/libvulkan.so.1", "/usr/lib/libvulkan.so.1",
                                        "/usr/lib64/libvulkan.so.1"))
    icds = any(glob.glob(p) for p in ("/usr/share/vulkan/icd.d/*.json", "/etc/vulkan/icd.d/*.json"))
    return loader and icds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def screenshot(rrd: str | os.PathLike, png: str | os.PathLike, *, frame: int | None = None,
               size: tuple[int, int] = (1600, 900), settle_s: float = 2.0,
               tries: int = 4) -> Path:
    """Open ``rrd`` in a headless Rerun viewer, go to ``frame`` and save a PNG screenshot.

    Without ``frame`` the viewer stays where the recording's blueprint opens it.
    Raises :class:`ViewerUnavailable` when the viewer does not start or answer.
    """
    rrd, png = Path(rrd).resolve(), Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    env = dict(os.environ)
    if not env.get("XDG_RUNTIME_DIR"):
        env["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="vo-viz-xdg-")
    with tempfile.TemporaryFile() as log:
        return _screenshot_with(log, _Shot(rrd, png, frame, size, settle_s, tries), port, env)


@dataclass(frozen=True)
class _Shot:
    """What :func:`screenshot` was asked for: the file, the picture, when and how big."""

    rrd: Path
    png: Path
    frame: int | None
    size: tuple[int, int]
    settle_s: float
    tries: int


def _screenshot_with(log, shot: _Shot, port: int, env: dict) -> Path:
    from rerun.experimental import ViewerClient

    rrd, png, frame, size = shot.rrd, shot.png, shot.frame, shot.size
    settle_s, tries = shot.settle_s, shot.tries

    proc = subprocess.Popen([_rerun_cli(), "--headless", "--hide-welcome-screen",
                             "--window-size", f"{size[0]}x{size[1]}", "--port", str(port)],
                            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        client, last = None, None
        deadline = time.monotonic() + 30
        while client is None and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                client.get_state()
            except (RuntimeError, OSError, TimeoutError, ValueError) as exc:  # not listening yet
                client, last = None, exc
                time.sleep(0.5)
        if client is None:
            log.seek(0)
            tail = log.read().decode(errors="replace")[-2000:]
            raise ViewerUnavailable(f"the headless viewer did not start ({last}): {tail}")
        client.open(str(rrd))
        time.sleep(settle_s)
        if frame is not None:
            client.set_time("frame", sequence=int(frame), play_state="paused")
            time.sleep(settle_s)
        for attempt in range(tries):
            try:
                client.save_screenshot(str(png))
                break
            except (RuntimeError, OSError, TimeoutError) as exc:  # software rendering: slow once
                if attempt == tries - 1:
                    raise ViewerUnavailable(f"the viewer took no screenshot: {exc}") from exc
        return png
    finally:
        stop_process(proc)


#: The viewer's chrome at 1600x900 (points): menu bar above the layout, collapsed time panel
#: below it, and a view's title bar.
TOP_BAR_PX, TIME_PANEL_PX, TITLE_BAR_PX = 36, 32, 26


def panel_pixels(img: np.ndarray, box: tuple[float, float, float, float],
                 margin: int = 6) -> np.ndarray:
    """The drawing area of the view at ``box`` (fractions of the layout, as
    :func:`viz.blueprint.chase_panel_box` gives) in a screenshot (H, W, 3), title bar left out."""
    h, w = img.shape[:2]
    top, height = TOP_BAR_PX, h - TOP_BAR_PX - TIME_PANEL_PX
    x0, y0, x1, y1 = box
    return img[int(top + y0 * height) + TITLE_BAR_PX + margin: int(top + y1 * height) - margin,
               int(x0 * w) + margin: int(x1 * w) - margin]


def drawn_share(panel: np.ndarray, background: tuple[int, int, int], grid: tuple[int, int, int],
                tol: float = 14.0) -> float:
    """Share of a 3D view's pixels that are neither its background nor its grid: pixels
    farther than ``tol`` (RGB) from the segment background..grid (grid lines are blended
    into the background, so every mix of the two counts as empty)."""
    p = panel.reshape(-1, 3).astype(float)
    b, g = np.asarray(background, float), np.asarray(grid, float)
    d = g - b
    t = np.clip((p - b) @ d / float(d @ d), 0.0, 1.0)
    dist = np.linalg.norm(p - (b + t[:, None] * d), axis=1)
    return float((dist > tol).mean())


def colour_pixels(panel: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> int:
    """How many pixels of ``panel`` (H, W, 3 RGB) are within ``tol`` of ``colour`` per channel."""
    return int((np.abs(panel.astype(int) - np.array(colour)).max(axis=2) < tol).sum())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m viz.screenshot", description=__doc__.split("\n\n")[0])
    p.add_argument("rrd")
    p.add_argument("png")
    p.add_argument("--frame", type=int, help="time cursor (frame timeline); default: the blueprint's")
    p.add_argument("--size", default="1600x900", help="viewer size in points, WxH")
    a = p.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    try:
        out = screenshot(a.rrd, a.png, frame=a.frame, size=(w, h))
    except ViewerUnavailable as exc:
        print(f"viz.screenshot: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
