#!/usr/bin/env python
"""Reproduce the STT-CBF paper's case studies: ``--case robot`` (mobile robot) or ``--case uav``.

    PYTHONPATH=. python scripts/reproduce_paper.py --case robot --out out/paper

Writes PNG figures and a JSON of the figures' data into ``--out``; the logic lives in
:mod:`sttcbf_gym.reproduce` (see its docstring for what each figure shows).
The case's files replace their namesakes in --out only when the run succeeded.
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
from sttcbf_gym.reproduce import main

if __name__ == "__main__":
    sys.exit(run_main(main))
