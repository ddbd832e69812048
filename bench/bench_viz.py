"""Recording size and speed of vo-viz on a fabricated full-length run.

Fabricates a run directory the size of KITTI sequence 09 (1,591 frames at the
network size 416x128, images on disk at 1241x376, one tracked car with masks
and GT object poses) with ``tests/viz_fixture.py``, writes recordings with the given
settings and prints MB, seconds and frames/s for each. ``--frames`` measures
a shorter run and extrapolates size linearly to ``--full`` frames (stated in
the output). Prints figures; asserts nothing about time.

    python3 -m bench.bench_viz                      # full 1591 frames
    python3 -m bench.bench_viz --frames 300 --configs 1:0.25 1:0.1 2:0.25
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from rerun.chunk import RrdReader

from tests.viz_fixture import make_run_dir
from viz.recording import DEFAULT_EVERY, DEFAULT_VOXEL, write_recording


def bytes_by_entity(path: Path) -> dict[str, int]:
    """Uncompressed Arrow bytes per entity (where the recording's size goes)."""
    out: dict[str, int] = {}
    for ch in RrdReader(path).stream():
        out[ch.entity_path] = out.get(ch.entity_path, 0) + ch.to_record_batch().nbytes
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1591, help="frames to fabricate (default 1591)")
    p.add_argument("--full", type=int, default=1591, help="frames to extrapolate to (default 1591)")
    p.add_argument("--size", default="416x128", help="network size WxH (default 416x128)")
    p.add_argument("--native", default="1241x376", help="image size on disk (default 1241x376)")
    p.add_argument("--configs", nargs="+", default=[f"{DEFAULT_EVERY}:{DEFAULT_VOXEL}"],
                   help="EVERY:VOXEL pairs to measure (default: the vo-viz defaults)")
    p.add_argument("--ply", action="store_true", help="also fuse the map and write a .ply")
    p.add_argument("--workdir", help="keep the fabricated run here instead of a temp dir")
    p.add_argument("--breakdown", action="store_true", help="print bytes per entity")
    a = p.parse_args(argv)
    size = tuple(int(v) for v in a.size.split("x"))
    native = tuple(int(v) for v in a.native.split("x"))

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(a.workdir) if a.workdir else Path(tmp)
        t0 = time.perf_counter()
        run = root / "run"
        if not (run / "run.json").is_file():
            run = make_run_dir(root, n_frames=a.frames, size=size, native=native)
        print(f"fabricated {a.frames} frames {size[0]}x{size[1]} (images {native[0]}x{native[1]}) "
              f"in {time.perf_counter() - t0:.1f} s at {root}")
        print(f"{'every':>5} {'voxel':>6} {'MB':>9} {'s':>8} {'frames/s':>9} "
              f"{'MB @' + str(a.full):>10} {'s @' + str(a.full):>9}")
        for cfg in a.configs:
            every, voxel = int(cfg.split(":")[0]), float(cfg.split(":")[1])
            out = root / f"bench_e{every}_v{voxel}.rrd"
            t = time.perf_counter()
            write_recording(run, out=out, every=every, voxel=voxel,
                            ply=(root / "map.ply") if a.ply else None)
            dt = time.perf_counter() - t
            mb = out.stat().st_size / 1e6
            k = a.full / a.frames
            print(f"{every:>5} {voxel:>6.2f} {mb:>9.1f} {dt:>8.1f} {a.frames / dt:>9.1f} "
                  f"{mb * k:>10.1f} {dt * k:>9.1f}" + ("" if k == 1 else "  (extrapolated)"))
            if a.breakdown:
                for ent, nb in sorted(bytes_by_entity(out).items(), key=lambda kv: -kv[1])[:10]:
                    print(f"      {ent:<32} {nb / 1e6:9.1f} MB (uncompressed Arrow)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
