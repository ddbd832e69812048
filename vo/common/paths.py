"""Where the toolkit finds its data by default."""

from __future__ import annotations

import os
from pathlib import Path

ENV_DATA_ROOT = "VO_DATA_ROOT"


def repository_root() -> Path:
    """The checkout this package was imported from (editable installs)."""
    return Path(__file__).resolve().parents[2]


def default_data_root() -> Path:
    """The data root used when no ``--data-root`` is given.

    Order: the ``VO_DATA_ROOT`` environment variable; the repository's
    ``sequences/`` folder when running from a checkout; otherwise
    ``~/.cache/struct2depth-vo/sequences``. A data root follows KITTI's
    ``dataset/`` layout: ``ROOT/sequences/NN/...`` and ``ROOT/poses/NN.txt``.
    """
    env = os.environ.get(ENV_DATA_ROOT)
    if env:
        return Path(env).expanduser()
    repo_sequences = repository_root() / "sequences"
    if (repository_root() / "pyproject.toml").exists():
        return repo_sequences
    return Path.home() / ".cache" / "struct2depth-vo" / "sequences"


def resolve_data_root(arg: str | os.PathLike | None) -> Path:
    """``--data-root`` if given, else :func:`default_data_root`."""
    return Path(arg).expanduser() if arg else default_data_root()
