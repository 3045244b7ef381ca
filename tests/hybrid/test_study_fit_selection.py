"""The study's switching fit: candidate fit lengths and label delays compared on the training session's last
episodes, held out of their fits, and the best kept."""

import warnings

import numpy as np
import pytest
from sklearn.metrics import balanced_accuracy_score

from hybrid.core.label_delay import advance_labels
from hybrid.models.hybrid_model import HybridModel
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.generate import session_plan, simulate_dataset
from hybrid.sim.scenarios import ScenarioConfig
from hybrid.study.protocol import BUTTON_LAGS, StudyScale, episode_arrays, fit_hybrid, label_graph

N_EPISODES = 5  # 20 % held out: the last one


@pytest.fixture(scope="module")
def session():
    config = SimulatorConfig(scenario=ScenarioConfig(duration=30.0))
    return simulate_dataset(5, session_plan(1, 1, N_EPISODES * 30.0 / 3600.0, 30.0), config=config)


def scale(steps, delays=(0.0,)):
    return StudyScale(name="selection", n_drivers=1, out_of_family_drivers=0, session_hours=N_EPISODES * 30 / 3600,
                      episode_seconds=30.0, polish_steps=0, batch_size=2, emissions=("switching",),
                      switching_fit_steps=steps, switching_label_delays=delays).check()


@pytest.mark.slow
def test_the_switching_fit_keeps_the_candidate_that_scores_best_on_the_held_out_episodes(session):
    """Two fit lengths x two label delays: each candidate fitted by hand on the first four episodes with its
    labels taken its delay earlier, its filtered posterior on the fifth scored by scikit-learn against that
    episode's labels taken the same delay earlier (posterior entry k: the mode that drove frame k to k + 1)."""
    fitted = fit_hybrid(session, scale((1, 6), (0.0, 0.5)), seed=0, emission="switching")
    candidates = [(1, 0.0), (1, 0.5), (6, 0.0), (6, 0.5)]
    assert sorted(fitted.validation_scores) == candidates and fitted.seconds > 0
    states, positions, velocities, present, labels = episode_arrays(session)
    by_hand = {}
    for n_steps, delay in candidates:
        model = HybridModel(graph=label_graph(labels), dt=session.dt, emission="switching")
        advanced = np.asarray(advance_labels(labels, np.ones(labels[:, 1:].shape), round(delay / session.dt)))
        train = model.episodes(states[:-1], positions[:-1], velocities[:-1], present[:-1], labels=advanced[:-1])
        model.fit(train, objective="supervised", n_steps=n_steps, polish_steps=0, batch_size=2, seed=0)
        held = model.episodes(states[-1:], positions[-1:], velocities[-1:], present[-1:])
        predicted = np.asarray(model.posterior(held).filtered).argmax(-1).ravel()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            by_hand[n_steps, delay] = (balanced_accuracy_score(advanced[-1, :-1], predicted), model)
        assert fitted.validation_scores[n_steps, delay] == pytest.approx(by_hand[n_steps, delay][0], abs=1e-12)
    best = max(by_hand, key=lambda c: (by_hand[c][0], -c[0], -c[1]))
    assert (fitted.n_steps, fitted.label_delay) == best
    np.testing.assert_array_equal(np.asarray(fitted.model.params.log_motion.natural_frequency),
                                  np.asarray(by_hand[best][1].params.log_motion.natural_frequency))
    # the delays make different fits: the comparison is not between copies
    assert not np.allclose(by_hand[6, 0.0][1].params.log_motion.natural_frequency,
                           by_hand[6, 0.5][1].params.log_motion.natural_frequency)


def test_one_candidate_length_fits_on_the_whole_session(session):
    fitted = fit_hybrid(session, scale((2,)), seed=0, emission="switching")
    assert fitted.n_steps == 2 and fitted.label_delay == 0.0 and fitted.validation_scores == {}
    assert fitted.model.history.step[-1] == 2


@pytest.mark.parametrize("steps", [150, (), (60, 60), (60, -1), (60.0,)])
def test_switching_fit_steps_must_be_distinct_non_negative_ints(steps):
    with pytest.raises(ValueError, match=r"switching_fit_steps must be a non-empty tuple of distinct non-negative"):
        scale(steps)


@pytest.mark.parametrize("delays", [0.3, (), (0.3, 0.3), (-0.1,), (float("nan"),), (True,)])
def test_switching_label_delays_must_be_distinct_delays(delays):
    with pytest.raises(ValueError, match=r"switching_label_delays must be a non-empty tuple of distinct delays"):
        scale((60,), delays)


@pytest.mark.parametrize("delays", [0.3, (), (0.3, 0.3), (-0.1,)])
def test_baseline_label_delays_must_be_distinct_delays(delays):
    with pytest.raises(ValueError, match=r"baseline_label_delays must be a non-empty tuple of distinct delays"):
        StudyScale(baseline_label_delays=delays).check()


def test_a_per_switch_candidate_is_checked_against_the_study_modes():
    assert StudyScale().check().switching_label_delays[-1] == BUTTON_LAGS
    with pytest.raises(ValueError, match=r"switching_label_delays: label_delay names mode 'TURN'"):
        StudyScale(switching_label_delays=(0.0, (("KEEP", "TURN", 0.3),))).check()
