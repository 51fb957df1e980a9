"""``python -m sim_link.analysis``: the analyses without the ground station."""

from __future__ import annotations

import sys

from sim_link.analysis.cli import main

if __name__ == "__main__":
    sys.exit(main())
