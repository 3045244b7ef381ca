"""The pure-function tier: arrays in, arrays out, for one episode (batch with ``jax.vmap``).

* ``modes``: KEEP / PREPARE / CHANGE and transition graphs (three and six modes).
* ``features``, ``environment``: the study's feature grid (and standard TTC/headway), the traffic context.
* ``guards``, ``static_classifier``: multinomial-logistic transitions and the study's static classifier.
* ``mode_dynamics``, ``joint``: per-mode closed-loop dynamics and the joint log-likelihoods.
* ``discretisation``: exact discretisation of linear SDEs (transition, process noise, inputs) for any step.
* ``lateral_motion``: a continuous-time lateral model per mode as the switching filters' parameters and offsets.
* ``fitting``, ``posterior``, ``sampling``, ``tempering``: gradient fits, mode posteriors (batch and streaming),
  rollouts of a fitted model, and the likelihood temperature from the training residuals.
"""
