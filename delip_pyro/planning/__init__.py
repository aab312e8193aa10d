"""Planning in POMDPs: the simulator protocol and the true simulator (:mod:`.simulator`), a fitted
model as a simulator (:mod:`.learned_simulator`), the particle filter (:mod:`.filtering`), POMCP
(:mod:`.pomcp`) and the agents built on them (:mod:`.agents`). Nothing here imports Pyro."""

from .pomcp import POMCP, POMCPConfig, SearchResult

__all__ = ["POMCP", "POMCPConfig", "SearchResult"]
