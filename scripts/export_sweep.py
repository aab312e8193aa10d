"""Copy a sweep's finished cells into a folder of results to commit, then rebuild its tables and figure.

    python scripts/export_sweep.py runs/paper results/paper

Keeps one record per cell (the latest finished one; failed attempts are dropped) from both folders,
so cells finished in earlier runs and already exported stay, and copies the sweep's ``sweep.json``
(its settings and every cell it plans). Cell folders, checkpoints and the shared pretrainings stay
behind. ``delip experiment --preset P --out COPY --resume`` on a copy of the exported folder then
runs only the cells still missing.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from delip_pyro.experiments.summary import finished, read_results
from delip_pyro.experiments.sweep import write_summaries
from delip_pyro.io import atomic_path


def finished_records(*folders: Path) -> list[dict]:
    """The latest ``status == "ok"`` record of each cell over the folders' ``results.jsonl``, in the
    order the cells first appear."""
    return list(finished([r for folder in folders for r in read_results(folder / "results.jsonl")]).values())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sweep", type=Path, help="the sweep's folder (results.jsonl, sweep.json)")
    p.add_argument("results", type=Path, help="the folder to write: results.jsonl, sweep.json, tables, figure")
    args = p.parse_args(argv)
    for name in ("results.jsonl", "sweep.json"):
        if not (args.sweep / name).exists():
            print(f"{args.sweep / name}: not found; is {args.sweep} a sweep's folder?", file=sys.stderr)
            return 2
    records = finished_records(args.results, args.sweep)
    args.results.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.results / "results.jsonl") as tmp:
        tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    shutil.copyfile(args.sweep / "sweep.json", args.results / "sweep.json")
    write_summaries(args.results)
    planned = len(json.loads((args.sweep / "sweep.json").read_text()).get("planned", []))
    print(f"{args.results}: {len(records)} of {planned} planned cells finished")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
