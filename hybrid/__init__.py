"""hybrid: the hybrid system of driver intent built on ``dynamics`` and ``estimation``.

Modes, the closed-loop drive, plots and the command line live here; later modules add features, guards,
the joint model, the batch simulator, datasets, importers and metrics.
"""
