"""``python -m groundstation``: the same commands as ``loadlift``."""

from __future__ import annotations

import sys

from groundstation.cli import main

if __name__ == "__main__":
    sys.exit(main())
