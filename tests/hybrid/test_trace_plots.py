"""Posterior-trace and anticipation figures: any number of modes and any frame rate, files written atomically,
shapes checked."""

import matplotlib.pyplot as plt
import numpy as np
import pytest

from hybrid.study.figures import plot_anticipation, plot_mode_trace

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("k, rate", [(2, 10.0), (3, 25.0), (6, 60.0)])
def test_mode_trace_for_any_number_of_modes_and_frame_rate(tmp_path, k, rate):
    time = 100.0 + np.arange(int(8 * rate)) / rate
    logits = np.sin(np.outer(time, np.arange(1, k + 1)))
    probabilities = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    modes = (np.arange(len(time)) * k // len(time)).astype(int)
    modes[:3] = -1  # unknown: not shaded
    path = plot_mode_trace(time, probabilities, modes, [f"M{j}" for j in range(k)], lane_exit_time=[104.0, np.nan],
                           title="trace", path=tmp_path / "sub" / "trace.png", secondary=probabilities[::-1])
    assert path.read_bytes()[:8] == PNG
    assert [p.name for p in path.parent.iterdir()] == ["trace.png"]


def test_mode_trace_returns_a_figure_or_draws_into_axes():
    time = np.linspace(0, 1, 11)
    probabilities = np.tile([0.7, 0.3], (11, 1))
    fig = plot_mode_trace(time, probabilities, np.zeros(11, int), ("KEEP", "CHANGE"))
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert legend == ["p(KEEP)", "p(CHANGE)", "true KEEP"]
    plt.close(fig)
    fig, axes = plt.subplots(2)
    assert plot_mode_trace(time, probabilities, np.ones(11, int), ("A", "B"), lane_exit_time=0.5, ax=axes[1]) is axes[1]
    assert any(line.get_linestyle() == ":" for line in axes[1].get_lines())
    plt.close(fig)


def test_mode_trace_rejects_shapes_that_disagree():
    time = np.arange(5.0)
    with pytest.raises(ValueError, match=r"probabilities must have shape \[T=5, K=3\]"):
        plot_mode_trace(time, np.ones((5, 2)), np.zeros(5, int), ("A", "B", "C"))
    with pytest.raises(ValueError, match=r"modes must have shape \[T=5\]"):
        plot_mode_trace(time, np.ones((5, 2)), np.zeros(4, int), ("A", "B"))
    with pytest.raises(ValueError, match=r"modes must be -1 \(unknown\) or 0 \.\. 1"):
        plot_mode_trace(time, np.ones((5, 2)), np.full(5, 2), ("A", "B"))


def test_anticipation_figure_marks_detected_and_missed(tmp_path):
    anticipation = np.array([1.2, np.nan, 3.5, 10.0])
    detected = np.array([True, False, True, True])
    path = plot_anticipation(anticipation, detected, ["a", "b", "c", "d"], max_horizon=10.0,
                             path=tmp_path / "anticipation.png")
    assert path.read_bytes()[:8] == PNG
    fig = plot_anticipation(anticipation, detected, max_horizon=10.0)
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert sorted(legend) == ["cap 10 s", "detected (3 of 4)", "mean 4.90 s", "missed (1)"]
    plt.close(fig)
    fig = plot_anticipation([], [])  # no lane changes: an empty, labelled figure
    assert fig.axes[0].texts[0].get_text() == "no lane changes"
    plt.close(fig)
    with pytest.raises(ValueError, match="finite anticipation_time"):
        plot_anticipation([np.nan], [True])
    with pytest.raises(ValueError, match=r"detected must have shape \[C=2\]"):
        plot_anticipation([1.0, 2.0], [True])


def test_recorded_traces_name_the_shading_recorded(tmp_path, monkeypatch):
    """A recording's labels come from its lane assignments, not from a known mode: the legend says so."""
    import hybrid.study.figures as figures
    from hybrid.study.recorded_report import write_traces

    legends = []

    def keep_legend(*args, **kwargs):
        fig = plot_mode_trace(*args, **{k: v for k, v in kwargs.items() if k != "path"})
        legends.append([t.get_text() for t in fig.axes[0].get_legend().get_texts()])
        plt.close(fig)
        return kwargs["path"]

    monkeypatch.setattr(figures, "plot_mode_trace", keep_legend)
    time = np.arange(20) / 25.0
    window = {"episode": 3, "index_in_episode": 0, "direction": 1, "detected": True, "anticipation_time": 0.4,
              "time": time, "filtered": np.tile([0.6, 0.4], (20, 1)), "smoothed": np.tile([0.5, 0.5], (20, 1)),
              "label": np.r_[np.zeros(10, int), np.ones(10, int)], "lane_exit_time": 0.6}
    assert write_traces(tmp_path, [window], ("KEEP", "CHANGE")) == [str(tmp_path / "trace_3_0.png")]
    assert legends == [["p(KEEP)", "p(CHANGE)", "smoothed", "lane exit", "recorded KEEP", "recorded CHANGE"]]
