"""``python -m vo.synth`` equals the ``vo-synth`` console script."""

import sys

from . import main

sys.exit(main())
