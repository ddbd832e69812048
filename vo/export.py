"""``python -m vo.export`` (the checkpoint exporter), kept for the command people type and for installs whose
scripts still name it; the code is :mod:`vo.cli.export` (issue 26)."""

from vo.cli.export import main

if __name__ == "__main__":
    raise SystemExit(main())
