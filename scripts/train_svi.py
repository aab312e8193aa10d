"""Train the DELIP model with SVI; the same as ``delip train`` (see ``--help``).

    python scripts/train_svi.py --data runs/d.npz --seed 0 --out runs/m.pt [--mode full|pretrain|rewards-only]
"""

import sys

from delip_pyro.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["train", *sys.argv[1:]]))
