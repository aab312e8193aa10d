"""Model-free baselines for the DELIP comparison: the DRQN (Hausknecht & Stone, 2015) in :mod:`.drqn`."""
