"""``python -m vo.run`` (vo-run), kept for the command people type and for installs whose
scripts still name it; the code is :mod:`vo.cli.run` (issue 26)."""

from vo.cli.run import main

if __name__ == "__main__":
    raise SystemExit(main())
