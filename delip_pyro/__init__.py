"""delip-pyro: DELIP (data-efficient model learning in POMDPs) in Pyro, with POMCP planning."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("delip-pyro")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"
