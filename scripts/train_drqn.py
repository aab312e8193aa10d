#!/usr/bin/env python
"""Train the DRQN baseline; the same options as ``delip drqn-train`` (see ``--help``).

Example: ``python scripts/train_drqn.py --data runs/full.npz --seed 0 --out runs/drqn.pt``
"""

from delip_pyro.baselines.drqn_cli import main

if __name__ == "__main__":
    raise SystemExit(main())
