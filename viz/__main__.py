"""``python -m viz`` is ``vo-viz``."""

import sys

from .cli import main

sys.exit(main())
