"""Defaults of ``vo-viz``'s flags, importable without rerun or open3d (``vo-viz --help``).

:mod:`viz.recording` holds the same values (a test checks they agree).
"""

DEFAULT_EVERY = 1
DEFAULT_VOXEL = 0.25  # metres with GT, network units otherwise
MIN_VOXEL = 1e-3  # finer grids exceed the map's key range (2^21 a side) on a street's scale
DEFAULT_MAX_DEPTH = 50.0  # clouds only; farther monocular depth is mostly clutter
DEFAULT_JPEG_QUALITY = 85
DEFAULT_ALIGN = "auto"  # se3 for a run written in metres (vo-run --camera-height), else sim3

LIBUSB_HINT = ("open3d needs the system library libusb-1.0, which is missing; install it "
               "with `sudo apt-get install libusb-1.0-0` (scripts/setup.sh does)")


def heavy_import_error(exc: BaseException) -> str:
    """One line for a failed import of rerun/open3d: what to install."""
    text = str(exc)
    if "libusb" in text:
        return LIBUSB_HINT
    return f"cannot import the recording libraries ({text}); run `bash scripts/setup.sh`"
