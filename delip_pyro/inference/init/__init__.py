"""The informed start of model learning: exact inference on a 1-D grid (:mod:`.grid_hmm`), Baum-Welch
with free per-cell maps (:mod:`.grid_em`), and the fit carried into the networks (:mod:`.start`)."""
