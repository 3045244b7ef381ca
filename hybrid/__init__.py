"""hybrid: the hybrid system of driver intent, built on ``dynamics`` and ``estimation``, in layers.

* ``core``: pure functions over arrays: modes and graphs, features, guards, mode dynamics, the joint likelihood,
  fitting, posteriors, sampling, the likelihood temperature.
* ``models``: the object tier: ``HybridModel``, its file format, the scikit-learn compatible estimators.
* ``sim``: scenarios, the synthetic driver population, labelling, the batch simulator, dataset generation.
* ``data``: the ``Dataset``, datasets on disk, atomic files, per-frame inputs; ``data.recorded``: highD and NGSIM
  importers and the highD export.
* ``metrics``: evaluation over numpy arrays (per frame, per manoeuvre, calibration, the drivers' behaviour).
* ``study``: the study's protocol, baselines, tables, figures and report; the fit to recorded data and its report.
* ``cli``: the ``hybrid-intent`` command line on top.

Imports point down only: ``cli > study > models | sim > data > core``; ``metrics`` needs numpy alone.
"""
