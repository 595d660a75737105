#!/usr/bin/env python
"""Train PPO behind the STT-CBF shield on a PT-RAS environment, then print the evaluation table.

    PYTHONPATH=. python scripts/train_ppo.py --quick                 # a few minutes on 2 cores
    PYTHONPATH=. python scripts/train_ppo.py --timesteps 300000 --n-envs 2 --out runs/ppo
    PYTHONPATH=. python scripts/train_ppo.py --no-shield --out runs/ppo_unshielded
    PYTHONPATH=. python scripts/train_ppo.py --executed-action --out runs/ppo_exec

Writes model.zip, vecnormalize.pkl, config.json, training_summary.json (violations counted
from info["cost"], throughput, wall clock), checkpoints/, monitor/, tb/ and eval/ into --out.
The logic lives in :mod:`sttcbf_gym.training`.
``--spec FILE.json`` trains on a custom spec. --out is written in a temporary folder beside
it and moved into place when training and evaluation succeeded (``--overwrite`` replaces an
existing one).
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
from sttcbf_gym.training import main

if __name__ == "__main__":
    sys.exit(run_main(main))
