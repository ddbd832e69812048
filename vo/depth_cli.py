"""``python -m vo.depth_cli`` (vo-depth), kept for the command people type and for installs whose
scripts still name it; the code is :mod:`vo.cli.depth_cli` (issue 26)."""

from vo.cli.depth_cli import main

if __name__ == "__main__":
    raise SystemExit(main())
