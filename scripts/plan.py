"""Evaluate an agent on the true robot-doors task; the same as ``delip plan`` (see ``--help``).

    python scripts/plan.py --oracle --episodes 100 --seed 0 --out runs/plan/oracle.json
"""

import sys

from delip_pyro.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["plan", *sys.argv[1:]]))
