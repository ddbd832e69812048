"""Render a still picture of a vo-viz recording (for READMEs and reports), from the .rrd itself.

Reads the recording back with ``rerun.chunk.RrdReader`` and draws, with
matplotlib (headless), a bird's-eye view (world x right, z forward; the
camera's y points down) of the fused map or the per-frame clouds, the
predicted and ground-truth trajectories, object tracks and motion arrows,
next to the input image, predicted depth and instance masks of one frame.

    python -m viz.render RECORDING.rrd OUT.png [--frame N]
"""

from __future__ import annotations

import argparse
import io
import os
import sys
from pathlib import Path

import numpy as np

from rundir.atomic import write_bytes_atomic


def _load(path: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    rows: dict[str, list] = {}
    for ch in RrdReader(path).stream():
        rb = ch.to_record_batch()
        frames = rb.column("frame").to_pylist() if "frame" in rb.schema.names else [None] * rb.num_rows
        for name in rb.schema.names:
            if ":" not in name:
                continue
            vals = rb.column(name).to_pylist()
            rows.setdefault(f"{ch.entity_path}#{name}", []).extend(zip(frames, vals))
    return rows


def _get(rows, entity, comp, frame="static"):
    out = []
    for f, v in rows.get(f"/{entity}#{comp}", []):
        if v is None:
            continue
        if frame == "static" and f is None or frame == "all" or f == frame:
            out.append((f, v))
    return out


def _cloud(rows: dict, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """The fused map (or all per-frame clouds): points (N, 3) world and RGB (N, 3) in [0, 1],
    at most ``max_points`` of them (a seeded random subset)."""
    pm = _get(rows, "world/map", "Points3D:positions")
    if pm:
        pts = np.asarray(pm[0][1], dtype=float)
        cols = np.asarray(_get(rows, "world/map", "Points3D:colors")[0][1], dtype=np.uint32)
    else:
        pl = _get(rows, "world/points", "Points3D:positions", "all")
        cl = _get(rows, "world/points", "Points3D:colors", "all")
        pts = np.concatenate([np.asarray(v, float) for _, v in pl])
        cols = np.concatenate([np.asarray(v, np.uint32) for _, v in cl])
    rgb = np.stack([(cols >> 24) & 255, (cols >> 16) & 255, (cols >> 8) & 255], -1) / 255.0
    if len(pts) > max_points:
        keep = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
        pts, rgb = pts[keep], rgb[keep]
    return pts, rgb


def _plot_trajectories(ax, rows: dict) -> None:
    """Ground-truth and predicted camera paths, seen from above (x, z)."""
    for ent, colour, lab in (("world/trajectory/gt", "tab:green", "ground truth"),
                             ("world/trajectory/pred", "tab:orange", "prediction (aligned)")):
        s = _get(rows, ent, "LineStrips3D:strips")
        if s:
            xyz = np.asarray(s[0][1][0])
            ax.plot(xyz[:, 0], xyz[:, 2], color=colour, lw=2, label=lab)


def _plot_object_tracks(ax, rows: dict) -> None:
    """Ground-truth (dotted) and predicted (solid) object tracks."""
    for ent, style, lab in (("world/objects/gt_tracks", ":", "GT object track"),
                            ("world/objects/tracks", "-", "object track")):
        for _, strips in _get(rows, ent, "LineStrips3D:strips"):
            for i, strip in enumerate(strips):
                xyz = np.asarray(strip)
                ax.plot(xyz[:, 0], xyz[:, 2], style, color="tab:purple" if style == "-"
                        else "tab:green", lw=1.5, label=lab if i == 0 else None)


def _plot_object_arrows(ax, rows: dict, frames: list, frame: int) -> None:
    """Object motion arrows of about 12 frames spread over the run, and of ``frame``."""
    for ent, colour, lab in (("world/objects/pred", "tab:red", "object motion"),
                             ("world/objects/gt", "tab:green", "GT object motion")):
        o = _get(rows, ent, "Arrows3D:origins", "all")
        v = _get(rows, ent, "Arrows3D:vectors", "all")
        first = True
        for (f, oo), (_, vv) in zip(o, v):
            if f % max(1, len(frames) // 12) and f != frame:
                continue
            oo, vv = np.asarray(oo), np.asarray(vv)
            ax.quiver(oo[:, 0], oo[:, 2], vv[:, 0], vv[:, 2], color=colour, angles="xy",
                      scale_units="xy", scale=1 / 3, width=0.004, label=lab if first else None)
            first = False


def _plot_camera(ax, rows: dict, frame: int) -> None:
    """The camera's position at ``frame``, a black triangle."""
    cam = [(f, v) for f, v in _get(rows, "world/camera", "Transform3D:translation", "all")
           if f == frame]
    if cam:
        c = np.asarray(cam[0][1]).reshape(-1)
        ax.plot(c[0], c[2], "k^", ms=9, label=f"camera, frame {frame}")


def _frame_the_path(ax, rows: dict) -> None:
    """Axis limits around the predicted path (padded), not the far outliers of the cloud."""
    traj = _get(rows, "world/trajectory/pred", "LineStrips3D:strips")
    if traj:
        xyz = np.asarray(traj[0][1][0])
        lo, hi = xyz.min(0), xyz.max(0)
        pad = max(15.0, 0.08 * float(np.ptp(xyz[:, [0, 2]])))
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[2] - pad, hi[2] + pad)


def _draw_birdseye(fig, rows: dict, frames: list, frame: int, pts: np.ndarray,
                   rgb: np.ndarray) -> None:
    """The left panel: cloud ``pts`` (N, 3) coloured ``rgb`` (N, 3), trajectories, object
    tracks and arrows, the camera at ``frame``."""
    ax = fig.add_axes([0.06, 0.08, 0.48, 0.85])
    ax.scatter(pts[:, 0], pts[:, 2], c=rgb, s=0.4, linewidths=0, rasterized=True)
    _plot_trajectories(ax, rows)
    _plot_object_tracks(ax, rows)
    _plot_object_arrows(ax, rows, frames, frame)
    _plot_camera(ax, rows, frame)
    _frame_the_path(ax, rows)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (right) [m with GT]")
    ax.set_ylabel("z (forward)")
    ax.set_title("bird's-eye view: fused cloud, trajectories, object motion")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.85)


def _mask_overlay(rows: dict, ent: str, ids: np.ndarray, panels: list) -> np.ndarray:
    """Instance ids (H, W) painted in their annotation colours over the input image (if it
    is the first panel, else over black): (H, W, 3) float in [0, 1]."""
    ctx = _get(rows, ent, "AnnotationContext:context")
    colour = {c["class_id"]: c["class_description"]["info"]["color"]
              for c in (ctx[0][1][0] if ctx else [])}
    base = panels[0][1].astype(float) / 255 if panels and panels[0][2] is None \
        else np.zeros(ids.shape + (3,))
    over = base.copy()
    for i in np.unique(ids[ids > 0]):
        c = colour.get(int(i), 0xFF0000FF)
        over[ids == i] = 0.45 * base[ids == i] + 0.55 * np.array(
            [(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255]) / 255
    return over


def _image_panels(rows: dict, frame: int) -> list[tuple[str, np.ndarray, str | None]]:
    """(title, image, colour map) of ``frame``: input image (RGB uint8), predicted depth
    (float, turbo) and instance masks over the image, those the recording holds."""
    import cv2

    panels = []
    enc = _get(rows, "world/camera/image", "EncodedImage:blob", frame)
    if enc:
        buf = np.frombuffer(bytes(enc[0][1][0]), np.uint8)
        panels.append(("input image", cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR),
                                                   cv2.COLOR_BGR2RGB), None))
    for ent, arch, title in (("world/camera/depth", "DepthImage", "predicted depth"),
                             ("world/camera/segmentation", "SegmentationImage", "instance masks")):
        b = _get(rows, ent, f"{arch}:buffer", frame)
        fm = _get(rows, ent, f"{arch}:format", frame)
        if not (b and fm):
            continue
        f0 = fm[0][1][0]
        dtype = np.float16 if arch == "DepthImage" else np.uint16
        img = np.frombuffer(bytes(b[0][1][0]), dtype).reshape(f0["height"], f0["width"])
        if arch == "DepthImage":
            panels.append((title, img.astype(float), "turbo"))
            continue
        panels.append((title + " over the image", _mask_overlay(rows, ent, img, panels), None))
    return panels


def _draw_strip(fig, rows: dict, panels: list, frame: int) -> None:
    """The right column: the image panels, then the aligned position error over the frames."""
    err = _get(rows, "errors/position_m", "Scalars:scalars", "all")
    n = len(panels) + (1 if err else 0)
    for i, (title, img, cmap) in enumerate(panels):
        a = fig.add_axes([0.58, 0.93 - (i + 1) * 0.86 / n + 0.03, 0.4, 0.86 / n - 0.05])
        a.imshow(img, cmap=cmap, interpolation="nearest")
        a.set_title(f"{title}, frame {frame}", fontsize=9)
        a.axis("off")
    if err:
        a = fig.add_axes([0.62, 0.07, 0.35, 0.86 / n - 0.08])
        e = sorted((f, v[0]) for f, v in err)
        a.plot([f for f, _ in e], [v for _, v in e], color="tab:blue")
        a.set_title("aligned position error (m with GT)", fontsize=9)
        a.set_xlabel("frame", fontsize=8)
        a.tick_params(labelsize=7)


def render_recording(rrd: str | os.PathLike, out_png: str | os.PathLike,
                     frame: int | None = None, max_points: int = 200_000) -> Path:
    """Draw ``rrd`` into ``out_png`` (written atomically); ``frame`` for the image strip (default: middle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _load(Path(rrd))
    frames = sorted({f for f, _ in _get(rows, "world/camera/depth", "DepthImage:buffer", "all")})
    if not frames:
        raise ValueError(f"{rrd}: no world/camera/depth rows (not a vo-viz recording?)")
    frame = frames[len(frames) // 2] if frame is None else frame

    pts, rgb = _cloud(rows, max_points)
    fig = plt.figure(figsize=(13, 6.2), dpi=110)
    _draw_birdseye(fig, rows, frames, frame, pts, rgb)
    _draw_strip(fig, rows, _image_panels(rows, frame), frame)
    bio = io.BytesIO()
    fig.savefig(bio, format="png")
    plt.close(fig)
    return write_bytes_atomic(out_png, bio.getvalue())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m viz.render", description=__doc__.splitlines()[0])
    p.add_argument("rrd", metavar="RECORDING.rrd")
    p.add_argument("out", metavar="OUT.png")
    p.add_argument("--frame", type=int, help="frame of the image strip (default: the middle one)")
    a = p.parse_args(argv)
    try:
        print(render_recording(a.rrd, a.out, frame=a.frame))
    except (ValueError, OSError) as exc:
        print(f"viz.render: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
