"""``python -m vo.train`` (vo-train), kept for the command people type and for installs whose
scripts still name it; the code is :mod:`vo.cli.train` (issue 26)."""

from vo.cli.train import main

if __name__ == "__main__":
    raise SystemExit(main())
