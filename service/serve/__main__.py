"""``python -m aerorom_service.serve [flags]``: the same as ``aerorom serve [flags]``."""

import sys

from .cli import main

sys.exit(main())
