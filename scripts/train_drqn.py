#!/usr/bin/env python
"""Train the DRQN baseline; the same as ``delip drqn-train`` (see ``--help``).

Example: ``python scripts/train_drqn.py --data runs/full.npz --seed 0 --out runs/drqn.pt``
"""

import sys

from delip_pyro.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["drqn-train", *sys.argv[1:]]))
