"""Planning in POMDPs: POMCP over any :class:`~delip_pyro.simulator.Simulator`."""

from .pomcp import POMCP, POMCPConfig, SearchResult

__all__ = ["POMCP", "POMCPConfig", "SearchResult"]
