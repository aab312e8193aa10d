"""The DRQN baseline: the network, its inputs and TD loss (:mod:`.network`), offline training
(:mod:`.train`) and the trained network as an agent (:mod:`.agent`)."""
