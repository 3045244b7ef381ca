"""Labels taken earlier to undo a labeller's lag: by hand on a short sequence (padding kept), bad delays named,
and ``HybridModel.fit(label_delay=...)`` the same fit as one on labels advanced by hand."""

import itertools

import jax
import numpy as np
import pytest

from hybrid.core.label_delay import (
    advance_frame_labels,
    advance_labels,
    describe_label_delay,
    label_delay_frames,
    per_switch_delay,
)
from hybrid.models.hybrid_model import HybridModel
from hybrid.sim.config import SimulatorConfig
from hybrid.sim.generate import session_plan, simulate_dataset
from hybrid.sim.scenarios import ScenarioConfig
from hybrid.study.protocol import episode_arrays, label_graph


def test_labels_move_earlier_and_the_last_observed_label_is_held():
    labels = np.array([[0, 0, 0, 1, 1, 2, 2, 0],
                       [0, 1, 1, 2, 0, 5, 5, 5]])  # the second episode observed to frame 4, padded after
    weights = np.array([[1, 1, 1, 1, 1, 1, 1],
                        [1, 1, 1, 1, 0, 0, 0]])
    np.testing.assert_array_equal(advance_labels(labels, weights, 2),
                                  [[0, 1, 1, 2, 2, 0, 0, 0],
                                   [1, 2, 0, 0, 0, 5, 5, 5]])
    np.testing.assert_array_equal(advance_labels(labels, weights, 0), labels)
    np.testing.assert_array_equal(advance_labels(labels[0], weights[0], 20), np.zeros(8))


def test_frame_labels_move_earlier_within_each_episode():
    labels = np.array([0, 0, 1, 1, 2,  0, 1, 2,  2])
    episode = np.array([7, 7, 7, 7, 7,  3, 3, 3,  9])  # ids in any order, each episode one run of frames
    np.testing.assert_array_equal(advance_frame_labels(labels, episode, 2), [1, 1, 2, 2, 2,  2, 2, 2,  2])
    np.testing.assert_array_equal(advance_frame_labels(labels, episode, 0), labels)
    rng = np.random.default_rng(0)
    batched = rng.integers(0, 3, size=(4, 25))  # the flat form of advance_labels on fully observed episodes
    np.testing.assert_array_equal(advance_frame_labels(batched.ravel(), np.repeat(np.arange(4), 25), 6),
                                  np.asarray(advance_labels(batched, np.ones((4, 24)), 6)).ravel())
    with pytest.raises(ValueError, match=r"labels and episode must both have shape \[N\]"):
        advance_frame_labels(labels, episode[:-1], 1)


@pytest.mark.parametrize("delay", [-0.1, float("nan"), float("inf"), "0.3", True, None])
def test_a_bad_label_delay_is_named(delay):
    with pytest.raises(ValueError, match="label_delay must be a finite number of seconds >= 0"):
        label_delay_frames(delay, 0.04)


def test_label_delay_frames_rounds_to_the_nearest_frame():
    assert label_delay_frames(0.3, 1 / 60) == 18 and label_delay_frames(0.3, 0.04) == 8
    assert label_delay_frames(0, 0.04) == 0


def test_fit_with_a_label_delay_is_the_fit_on_labels_advanced_by_hand():
    config = SimulatorConfig(scenario=ScenarioConfig(duration=20.0))
    data = simulate_dataset(3, session_plan(1, 1, 3 * 20.0 / 3600.0, 20.0), config=config)
    states, positions, velocities, present, labels = episode_arrays(data)
    by_hand = labels.copy()
    for e in range(labels.shape[0]):
        by_hand[e] = np.concatenate([labels[e, 9:], np.repeat(labels[e, -1:], 9)])  # 0.15 s at 60 Hz
    assert (by_hand != labels).any()
    fits = []
    every_switch = {(a, b): 0.15 for a in ("KEEP", "PREPARE", "CHANGE") for b in ("KEEP", "PREPARE", "CHANGE")
                    if a != b}  # per switch, all equal: the same labels
    for delay, used in ((0.15, labels), (0.0, by_hand), (every_switch, labels)):
        model = HybridModel(graph=label_graph(labels), dt=data.dt, emission="switching")
        episodes = model.episodes(states, positions, velocities, present, labels=used)
        fits.append(model.fit(episodes, objective="supervised", n_steps=3, polish_steps=0, batch_size=3,
                              label_delay=delay))
    for other in fits[1:]:
        for a, b in zip(jax.tree_util.tree_leaves(fits[0].params), jax.tree_util.tree_leaves(other.params),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert fits[0].innovation_temperature == other.innovation_temperature
    with pytest.raises(ValueError, match="label_delay"):
        fits[0].fit(episodes, n_steps=1, label_delay=-1.0)


def test_fit_recorded_with_a_label_delay_is_the_fit_on_a_recording_whose_labels_were_advanced_by_hand(tmp_path):
    """``fit_recorded(label_delay=0.2)`` on the small highD recording of ``test_import_highd`` (25 Hz: 5 frames)
    gives the parameters of the same fit on a copy whose labels were moved 5 frames earlier, episode by episode,
    by hand; the report says the delay."""
    from hybrid.data.dataset import Dataset
    from hybrid.data.recorded.highd import read_highd
    from hybrid.study.recorded_fit import fit_recorded
    from tests.hybrid.test_import_highd import write_recording

    dataset = read_highd(write_recording(tmp_path))
    labels = np.asarray(dataset.frames["label"]).copy()
    bounds = dataset.episode_bounds
    for lo, hi in itertools.pairwise(bounds):
        labels[lo:hi] = np.concatenate([labels[lo + 5:hi], np.repeat(labels[hi - 1:hi], min(5, hi - lo))])[:hi - lo]
    assert (labels != dataset.frames["label"]).any()
    advanced = Dataset({**dataset.frames, "label": labels.astype(dataset.frames["label"].dtype)}, dataset.episodes,
                       dataset.meta)
    options = {"window": 2.0, "n_steps": 2, "polish_steps": 0, "batch_size": 4}
    delayed, report = fit_recorded(dataset, label_delay=0.2, **options)
    by_hand, plain = fit_recorded(advanced, **options)
    for a, b in zip(jax.tree_util.tree_leaves(delayed.params), jax.tree_util.tree_leaves(by_hand.params),
                    strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    assert report.label_delay_s == 0.2 and plain.label_delay_s == 0.0
    as_recorded, _ = fit_recorded(dataset, **options)
    assert not all(np.allclose(np.asarray(a), np.asarray(b)) for a, b in zip(
        jax.tree_util.tree_leaves(as_recorded.params), jax.tree_util.tree_leaves(delayed.params), strict=True))


def test_the_command_line_takes_a_label_delay_and_the_summary_says_it(tmp_path, capsys):
    from hybrid.cli import main
    from hybrid.study.recorded_report import _fit_line

    with pytest.raises(SystemExit) as stop:
        main(["fit-recorded", "--highd", str(tmp_path), "--label-delay", "-1", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "--label-delay" in capsys.readouterr().err
    fit = {"objective": "supervised", "n_windows": 3, "window_frames": 50, "n_lane_change_windows": 1, "n_steps": 2,
           "final_loss": 1.0, "seconds": 1.0, "label_delay_s": 0.3}
    assert "The labels were taken 0.3 s earlier (`--label-delay`)." in _fit_line(fit, {})[0]
    assert "earlier" not in _fit_line({**fit, "label_delay_s": 0.0}, {})[0]


def test_each_kind_of_switch_moves_by_its_own_delay():
    """By hand: KEEP->PREPARE 3 frames earlier, PREPARE->CHANGE 1, CHANGE->KEEP 2; a switch stops one frame after
    the one ahead of it (no segment vanishes, so no new kind of switch appears); none moves before its episode's
    first frame."""
    frames = np.zeros((3, 3), int)
    frames[0, 1], frames[1, 2], frames[2, 0] = 3, 1, 2
    labels = np.array([0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(advance_frame_labels(labels, np.zeros_like(labels), frames),
                                  [0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 0, 0, 1, 1, 1, 1, 1])
    crowded = np.array([2, 2, 2, 2, 0, 1, 1, 1])  # CHANGE->KEEP moves to 2, KEEP->PREPARE would too: 3
    np.testing.assert_array_equal(advance_frame_labels(crowded, np.zeros_like(crowded), frames),
                                  [2, 2, 0, 1, 1, 1, 1, 1])
    two = np.array([0, 1, 1, 1, 2, 2])
    np.testing.assert_array_equal(advance_frame_labels(two, np.array([0, 0, 0, 1, 1, 1]), frames),
                                  [1, 1, 1, 2, 2, 2])
    batched = np.stack([labels[:12], labels[:12]])
    batched[1, 8:] = 9  # the second episode observed to frame 7, padded after: padding keeps its labels
    weights = np.ones((2, 11))
    weights[1, 7:] = 0
    np.testing.assert_array_equal(advance_labels(batched, weights, frames),
                                  [[0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2],
                                   [0, 0, 1, 1, 1, 1, 1, 1, 9, 9, 9, 9]])


def test_equal_delays_per_switch_are_one_delay():
    """Wherever no two switches lie within an episode's first ``n`` frames (there the int form drops the segment
    between them)."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(0, 7))
        episodes = []
        for _ in range(4):
            seq = np.repeat(rng.integers(0, 3, size=5), rng.integers(1, 8, size=5))
            episodes.append(np.concatenate([np.repeat(seq[:1], n + 1), seq]))
        labels = np.concatenate(episodes)
        episode = np.repeat(np.arange(4), [len(e) for e in episodes])
        np.testing.assert_array_equal(advance_frame_labels(labels, episode, np.full((3, 3), n)),
                                      advance_frame_labels(labels, episode, n))


def test_a_delay_per_switch_in_frames_by_mode_name():
    names = ("KEEP", "PREPARE", "CHANGE")
    frames = label_delay_frames({("KEEP", "PREPARE"): 0.45, ("CHANGE", "KEEP"): 0.25}, 1 / 60, names)
    expected = np.zeros((3, 3), int)
    expected[0, 1], expected[2, 0] = 27, 15
    np.testing.assert_array_equal(frames, expected)
    assert per_switch_delay({("CHANGE", "KEEP"): 0.25, ("KEEP", "PREPARE"): 0.45}) == (
        ("CHANGE", "KEEP", 0.25), ("KEEP", "PREPARE", 0.45))
    assert describe_label_delay((("KEEP", "PREPARE", 0.45),)) == "KEEP->PREPARE 0.45 s"
    assert describe_label_delay(0.3) == "0.3 s"
    for bad, match in ((((("KEEP", "TURN", 0.2),)), "names mode 'TURN'"),
                       ((("KEEP", "KEEP", 0.2),), "is not a switch"),
                       ((("KEEP", "PREPARE", -1.0),), r"label_delay\[KEEP->PREPARE\] must be a finite number"),
                       ((("KEEP", 0.2),), r"entries must be \(from mode, to mode, seconds\)")):
        with pytest.raises(ValueError, match=match):
            label_delay_frames(bad, 1 / 60, names)
    with pytest.raises(ValueError, match="needs the mode names"):
        label_delay_frames((("KEEP", "PREPARE", 0.45),), 1 / 60)


def _switch_kinds(labels, episode):
    """The set of (from, to) switches ``labels [N]`` make within the episodes ``episode [N]``."""
    switch = (episode[1:] == episode[:-1]) & (labels[1:] != labels[:-1])
    return set(zip(labels[:-1][switch].tolist(), labels[1:][switch].tolist(), strict=True))


def test_a_delay_per_switch_makes_no_new_kind_of_switch():
    rng = np.random.default_rng(4)
    for _ in range(100):
        labels = np.repeat(rng.integers(0, 3, size=20), rng.integers(1, 6, size=20))
        episode = np.repeat(np.arange(3), -(-labels.size // 3))[: labels.size]
        frames = rng.integers(0, 9, size=(3, 3))
        moved = advance_frame_labels(labels, episode, frames)

        assert _switch_kinds(moved, episode) <= _switch_kinds(labels, episode)
        assert all(set(moved[episode == e]) <= set(labels[episode == e]) for e in range(3))


def test_fit_recorded_names_a_delay_per_switch_as_not_taken(tmp_path):
    from hybrid.data.recorded.highd import read_highd
    from hybrid.study.recorded_fit import fit_recorded
    from tests.hybrid.test_import_highd import write_recording

    dataset = read_highd(write_recording(tmp_path))
    with pytest.raises(ValueError, match="label_delay must be one number of seconds here"):
        fit_recorded(dataset, label_delay={("KEEP", "CHANGE"): 0.2})
    with pytest.raises(ValueError, match="label_delay must be a finite number of seconds >= 0"):
        fit_recorded(dataset, label_delay=-0.2)
