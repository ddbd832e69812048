"""3D inspection of vo-run run directories: Rerun recordings and open3d point clouds.

Reads only the run directory (docs/run-directory.md); never imports torch or ``vo``.
Entry points: :func:`viz.recording.write_recording` and the ``vo-viz`` command.
"""

__all__ = ["write_recording"]


def __getattr__(name: str):
    # Lazy: importing viz must not pull in rerun/open3d for callers that only want the reader.
    if name == "write_recording":
        from .recording import write_recording
        return write_recording
    raise AttributeError(name)
