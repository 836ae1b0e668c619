"""``python -m translume.app.cli``: the ``translume`` command (as ``python -m translume``)."""

import sys

from translume.app.cli import main

sys.exit(main())
