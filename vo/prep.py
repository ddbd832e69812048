"""``python -m vo.prep`` (vo-prep), kept for the command people type and for installs whose
scripts still name it; the code is :mod:`vo.cli.prep` (issue 26)."""

from vo.cli.prep import main

if __name__ == "__main__":
    raise SystemExit(main())
