"""Train the DELIP model with SVI (the same options as ``delip train``).

    python scripts/train_svi.py --data runs/d.npz --seed 0 --out runs/m.pt [--mode full|pretrain|rewards-only]
"""

from __future__ import annotations

import argparse
import sys

from delip_pyro.cli import CommandError
from delip_pyro.data import DatasetError
from delip_pyro.training import _cmd_train, add_train_arguments


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_train_arguments(p)
    args = p.parse_args(argv)
    try:
        return _cmd_train(args)
    except (CommandError, DatasetError, FileExistsError, ValueError) as e:
        print(f"train_svi: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
