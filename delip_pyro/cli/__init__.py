"""The ``delip`` command line (also ``python -m delip_pyro``).

Each command is one module of this package with ``add_arguments(parser)`` and ``run(args) -> int``,
calling the library. Only the module of the command being run is imported, so ``delip --help`` and
``delip info`` load neither torch nor Pyro.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
from pathlib import Path

from .. import __version__

# command -> (its module in this package, its one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("collect", "collect random-policy trajectories into a .npz dataset"),
    "info": ("info", "describe a dataset: episodes, steps, rewards, metadata"),
    "train": ("train", "fit the DELIP model and guide with SVI (Full-Env, pretrain, Rewards-Only)"),
    "evaluate-model": ("evaluate_model", "model-quality diagnostic of a trained DELIP checkpoint (doors found, ...)"),
    "plan": ("plan", "evaluate an agent (oracle, DELIP model, DRQN, random) on the true task"),
    "drqn-train": ("train_drqn", "train the DRQN baseline on an offline dataset"),
    "experiment": ("experiment", "the paper's sweep: return and regret vs training episodes"),
}


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``delip`` parser with every command listed; only ``command``'s options are added (its
    module is imported for them), so building it for ``--help`` or one light command stays light."""
    parser = argparse.ArgumentParser(prog="delip", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"delip-pyro {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            mod = importlib.import_module(f"{__name__}.{module}")
            mod.add_arguments(p)
            p.set_defaults(func=mod.run)
    return parser


def command_of(argv: list[str]) -> str | None:
    """The command ``argv`` names: its first word that is not an option (``delip`` has no option
    that takes a value before the command)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    """Run ``delip ARGV``; a user-facing failure is one line on stderr and exit status 2."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(command_of(argv)).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    # DatasetError, CheckpointError and TrainingError are ValueErrors
    except (CommandError, FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"delip {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"delip {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into a reader that stopped early (`delip info F | head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


# ---- output paths, checked before any work ------------------------------------------------------
def check_output(path: str | os.PathLike, force: bool = False, resume: bool | None = None) -> Path:
    """The output file ``path``, refused before the command spends any time: if it is a folder, if
    it exists (unless ``force``, or ``resume`` for a command that can continue it; None: one that
    cannot), or if it cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise CommandError(f"{path}: is a folder; give the path of a file")
    if path.exists() and not (force or resume):
        how = "pass --force to replace it" if resume is None else "pass --resume to continue it or --force to replace it"
        raise CommandError(f"{path}: already exists; {how}")
    check_writable_folder(path.parent, path)
    return path


def check_writable_folder(folder: str | os.PathLike, named: str | os.PathLike | None = None) -> Path:
    """``folder``, refused if it cannot be created or written in; the error names ``named`` (default
    ``folder``). Nothing is created: a file is made and removed in its nearest existing ancestor."""
    folder, named = Path(folder), Path(named if named is not None else folder)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise CommandError(f"{named}: cannot be written: {existing} is not a folder")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as e:
        raise CommandError(f"{named}: cannot be written: {existing}: {e.strerror or e}") from None
    return folder
