#!/usr/bin/env python
"""Evaluate policies on a PT-RAS environment and report spec satisfaction.

    PYTHONPATH=. python scripts/evaluate.py --policy runs/ppo/model.zip --policy zero \
        --episodes 500 --out runs/ppo/eval

Policies: an SB3 ``.zip`` (its ``config.json`` and ``vecnormalize.pkl`` are read from the same
folder) or a built-in (zero = min-norm STT-CBF under the shield, random, adversarial,
adversarial-mixed, stt-baseline); ``--shield on|off|both``. Prints the table and writes
``evaluation.json``, ``evaluation.csv``, ``episodes.csv``, ``trajectories.png`` and
``satisfaction.png`` into ``--out``. The logic lives in :mod:`sttcbf_gym.evaluation`.
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from sttcbf_gym.cli import run_main
except ImportError:  # run from a checkout without PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from sttcbf_gym.cli import run_main
from sttcbf_gym.evaluation import main

if __name__ == "__main__":
    sys.exit(run_main(main))
