"""Is a fitted model any good? The latent-position alignment (:mod:`.alignment`), the runs of a signal
along a grid (:mod:`.regions`), the model-quality figures (:mod:`.quality`) and their plot (:mod:`.plots`)."""
