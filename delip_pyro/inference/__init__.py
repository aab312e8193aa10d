"""Model learning: the generative model, the guide and its mixture, the objectives, the SVI trainer,
the checkpoint loader, and the grid-EM start (:mod:`delip_pyro.inference.init`)."""
