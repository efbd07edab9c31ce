"""One progress bar over several steps (`nsff_core.progress.phased`), against numbers worked by hand."""
from nsff_core.progress import TRAIN_PHASES, phased


def test_phased_progress_spans_the_steps_and_never_goes_down():
    seen = []
    p = phased(lambda s, f, m: seen.append((s, round(f, 4))), {"a": (0.0, 0.5), "b": (0.5, 1.0)})
    for step, fraction in (("a", 0.5), ("a", 1.0), ("b", 0.0), ("b", 0.5), ("a", 0.2), ("other", 0.9)):
        p(step, fraction, "")
    # a: half of its half; b starts where a ended; a late report of a, and a step not named (its own 0.9),
    # do not take the bar back
    assert seen == [("a", 0.25), ("a", 0.5), ("b", 0.5), ("b", 0.75), ("a", 0.75), ("other", 0.9)]


def test_the_training_phases_tile_the_bar():
    spans = sorted(TRAIN_PHASES.values())
    assert spans[0][0] == 0.0 and spans[-1][1] == 1.0
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
