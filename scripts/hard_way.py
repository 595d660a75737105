#!/usr/bin/env python
"""The shield tested the hard way: shielded and unshielded episodes, one JSON of counts.

    python scripts/hard_way.py --episodes 10000 --seed 0 --workers 2 --uav-episodes 6 \
        --out hard_way.json

Random 2-D and 3-D specs, starts near the edge of S, disturbances up to the viability edge
("random", "worst", a user callable), adversarial policies, relative degree 1 and 2,
control periods 0.05-0.2 s. Every shielded episode must be refused with a named error or
safe on the dense trajectory with zero unverified steps; the unshielded control groups
must fail. ``--time-budget S`` stops starting new scenarios after S seconds;
``--scenario I`` reruns one scenario of a failure record. Exit 0 iff the acceptance holds.
The logic lives in :mod:`sttcbf_gym.stress`.
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from sttcbf_gym.cli import run_main
except ImportError:  # run from a checkout without PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from sttcbf_gym.cli import run_main
from sttcbf_gym.stress import main

if __name__ == "__main__":
    sys.exit(run_main(main))
