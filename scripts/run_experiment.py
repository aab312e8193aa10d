"""Run the paper's experiment (same options as `delip experiment`), e.g.

    python scripts/run_experiment.py --preset quick --out runs/quick
"""

from delip_pyro.cli.experiment import main

if __name__ == "__main__":
    raise SystemExit(main())
