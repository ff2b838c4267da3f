"""The progress helper: a tqdm bar on a terminal, plain periodic lines elsewhere (cds/progress.py)."""

import io

from cds.progress import StepProgress, progress


class FakeTTY(io.StringIO):
    def isatty(self):
        return True


def test_not_a_terminal_gives_whole_lines_with_counts(monkeypatch):
    monkeypatch.setenv("CDS_PROGRESS_EVERY", "0")
    out = io.StringIO()
    assert list(progress(range(4), desc="reports", unit="PDFs", file=out)) == [0, 1, 2, 3]
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert [line.split(" ", 2)[1] for line in lines] == ["0/4", "1/4", "2/4", "3/4", "4/4"]
    assert all(line.startswith("reports: ") for line in lines) and lines[-1].startswith("reports: 4/4 (100%)")


def test_lines_are_periodic(monkeypatch):
    monkeypatch.setenv("CDS_PROGRESS_EVERY", "3600")  # nothing between the first and the last line
    out = io.StringIO()
    for _ in progress(range(500), desc="sweep", unit="trials", file=out):
        pass
    assert [line.split(" ", 2)[1] for line in out.getvalue().splitlines()] == ["0/500", "500/500"]


def test_step_progress_follows_the_training_callback(monkeypatch):
    monkeypatch.setenv("CDS_PROGRESS_EVERY", "0")
    out = io.StringIO()
    bar = StepProgress(desc="training", file=out)
    for step in (10, 20, 30):
        bar(step, 30, {"loss": 0.5 / step, "msbe": None, "steps_per_s": 100.0})
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("training: 0/30") and lines[-1].startswith("training: 30/30 (100%)")
    assert "loss=0.01667" in lines[-1] and "msbe" not in lines[-1]  # the latest loss; no MSBE yet


def test_disabled_draws_nothing():
    out = io.StringIO()
    assert sum(progress(range(3), desc="x", enabled=False, file=out)) == 3
    assert out.getvalue() == ""


def test_a_terminal_gets_a_redrawn_bar():
    out = FakeTTY()
    for _ in progress(range(3), desc="bar", file=out):
        pass
    assert "\r" in out.getvalue() and "bar: 100%" in out.getvalue()
