"""``python -m eval`` is ``vo-eval``."""

import sys

from eval.cli import main

sys.exit(main())
