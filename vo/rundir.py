"""The run-directory writer lives in the torch-free :mod:`rundir` package (shared with eval
and viz); this module keeps ``vo.rundir``'s names working."""

from rundir.format import RUN_FORMAT, RUN_FORMAT_VERSION, is_run_dir
from rundir.writer import (
    RunWriter,
    check_out_dir,
    package_versions,
    remove_stale_partials,
)

__all__ = ["RUN_FORMAT", "RUN_FORMAT_VERSION", "RunWriter", "check_out_dir", "is_run_dir",
           "package_versions", "remove_stale_partials"]
