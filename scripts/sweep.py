#!/usr/bin/env python
"""Evaluation and training sweeps on Ray (or serially), resumable, one table per sweep.

    python scripts/sweep.py --random-specs --policy zero --policy random --shield both \
        --episodes 1000 --chunk 50 --workers 2 --out runs/sweep

``--address auto`` (or ``ray://host:10001``) joins an existing Ray cluster; without it a local
Ray instance is started. ``--serial`` runs in this process without Ray. ``--config grid.json``
takes the whole grid (:class:`sttcbf_gym.sweep.SweepConfig`, including a ``train`` section).
Rerunning with the same ``--out`` skips finished chunks. Writes ``evaluation.json``,
``evaluation.csv``, ``episodes.csv`` (the schema of ``scripts/evaluate.py``) and ``sweep.json``.
The logic lives in :mod:`sttcbf_gym.sweep`.
``--spec FILE.json`` (repeatable) runs the grid on custom specs.
Usage errors (bad values, unknown names, missing or malformed files, a model that does not fit
the env) print one line and exit 2 before any work starts; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from sttcbf_gym.cli import run_main
except ImportError:  # run from a checkout without PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from sttcbf_gym.cli import run_main
from sttcbf_gym.sweep import main

if __name__ == "__main__":
    sys.exit(run_main(main))
