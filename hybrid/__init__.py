"""hybrid: the hybrid system of driver intent, built on ``dynamics`` and ``estimation``.

* ``modes``: KEEP / PREPARE / CHANGE, transition graphs (three and six modes).
* ``features``, ``environment``: the study's feature grid (and standard TTC/headway), the traffic context.
* ``guards``, ``static_classifier``: multinomial-logistic transitions and the study's static classifier.
* ``mode_dynamics``, ``joint``: per-mode closed-loop dynamics, the joint log-likelihoods.
* ``fitting``, ``posterior``, ``sampling``, ``model``, ``model_io``: fits, posteriors, rollouts, the ``HybridModel``
  object and its files; ``tempering``: the posterior's likelihood temperature from the training residuals.
* ``classifier``: scikit-learn compatible classifiers.
* ``scenarios``, ``drivers``, ``labelling``, ``simulator``: sampled traffic scenes, the synthetic driver population
  (logistic and rule drivers), button labelling, the batch simulator with sensors and tracks in the loop.
* ``dataset``, ``dataset_io``, ``generate``, ``timing_table``: datasets, their Parquet chunks and manifest, streamed
  generation with resume, the study's Table I of a dataset.
* ``highd``, ``ngsim``, ``recorded``: importers of recorded traffic; ``highd_export``: a dataset written in highD's
  format; ``recorded_fit``: a model fitted to recorded data, its posterior on every frame, per-manoeuvre scores.
* ``metrics``: per-frame, per-manoeuvre, calibration and driver-behaviour metrics.
* ``baselines``, ``study``, ``study_figures``, ``study_report``: the study's SVM / RF / LR baselines, the whole
  study on synthetic drivers (``hybrid-intent reproduce``), its figures, and its tables, figures and report on disk.
* ``files``: atomic writes and JSON-safe values; ``devices``: one JAX CPU device per core.
* ``scheduled_drive``, ``plots``, ``trace_plots``, ``recorded_report``, ``cli``: the closed-loop drive, figures
  (posterior traces, anticipation), the files of a fit on recorded data, and the command line.
"""
