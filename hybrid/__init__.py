"""hybrid: the hybrid system of driver intent, built on ``dynamics`` and ``estimation``.

* ``modes``: KEEP / PREPARE / CHANGE, transition graphs (three and six modes).
* ``features``, ``environment``: the study's feature grid (and standard TTC/headway), the traffic context.
* ``guards``, ``static_classifier``: multinomial-logistic transitions and the study's static classifier.
* ``mode_dynamics``, ``joint``: per-mode closed-loop dynamics, the joint log-likelihoods.
* ``fitting``, ``posterior``, ``sampling``, ``model``, ``model_io``: fits, posteriors, rollouts, the ``HybridModel``
  object and its files.
* ``classifier``: scikit-learn compatible classifiers.
* ``scheduled_drive``, ``plots``, ``cli``: the closed-loop drive, figures and the command line.
"""
