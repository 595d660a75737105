#!/usr/bin/env python
"""Evaluate policies on a PT-RAS environment and report spec satisfaction.

    PYTHONPATH=. python scripts/evaluate.py --policy runs/ppo/model.zip --policy zero \
        --episodes 500 --out runs/ppo/eval-500

Policies: an SB3 ``.zip`` (its ``config.json`` and ``vecnormalize.pkl`` are read from the same
folder) or a built-in (zero = min-norm STT-CBF under the shield, random, adversarial,
adversarial-mixed, stt-baseline); ``--shield on|off|both``. Prints the table and writes
``evaluation.json``, ``evaluation.csv``, ``episodes.csv``, ``trajectories.png`` and
``satisfaction.png`` into ``--out``. The logic lives in :mod:`sttcbf_gym.evaluation`.
``--spec FILE.json`` evaluates on a custom spec; progress over the episodes goes to stderr
(``--quiet``: none). --out is written in a temporary folder beside it and moved into place when
the run succeeded (``--overwrite`` replaces an existing one).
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
from sttcbf_gym.evaluation import main

if __name__ == "__main__":
    sys.exit(run_main(main))
