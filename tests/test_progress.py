"""Progress lines: rate and ETA from a fake clock, a bar on a terminal, log lines elsewhere."""

import io

import pytest

from rdm_jax import progress


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class _Tty(io.StringIO):
    def isatty(self):
        return True


@pytest.mark.parametrize(
    "seconds, text",
    [(0, "0s"), (59.4, "59s"), (61, "1m01s"), (3599, "59m59s"), (7620, "2h07m")],
)
def test_format_duration(seconds, text):
    assert progress.format_duration(seconds) == text


@pytest.mark.parametrize("bad", [float("inf"), float("nan"), -1.0])
def test_format_duration_unknown(bad):
    assert progress.format_duration(bad) == "?"


def test_log_lines_carry_rate_and_eta():
    clock, lines = _Clock(), []
    p = progress.Progress(
        "data",
        1000,
        "steps",
        stream=io.StringIO(),
        log=lambda f, *a: lines.append(f % a),
        clock=clock,
    )
    assert not p.tty
    clock.t += 10.0
    text = p.update(250, "loss 0.5")
    # 250 steps in 10 s = 25 steps/s; 750 left at that rate = 30 s.
    assert text == "data: 250/1000 steps (25 steps/s, ETA 30s) loss 0.5"
    assert lines == [text]
    clock.t += 10.0
    assert p.advance(250) == "data: 500/1000 steps (25 steps/s, ETA 20s)"
    assert p.done == 500


def test_resumed_run_counts_only_its_own_units():
    clock = _Clock()
    p = progress.Progress("train", 100, start=40, log=lambda *a: None, clock=clock)
    clock.t += 2.0
    # 20 steps done here in 2 s: 10 steps/s, 40 left -> 4 s.
    assert p.update(60) == "train: 60/100 steps (10 steps/s, ETA 4s)"


def test_t0_is_the_job_start():
    clock = _Clock()
    p = progress.Progress("x", 10, log=lambda *a: None, clock=clock, t0=clock.t - 5.0)
    assert p.rate(5) == pytest.approx(1.0)


def test_terminal_bar_redraws_in_place_and_ends_line():
    clock, stream, lines = _Clock(), _Tty(), []
    p = progress.Progress(
        "ep", 4, "episodes", stream=stream, log=lambda f, *a: lines.append(f), clock=clock
    )
    assert p.tty
    clock.t += 1.0
    p.update(1)
    clock.t += 1.0
    p.update(2)
    p.close()
    out = stream.getvalue()
    assert lines == []  # a terminal gets the bar, not log lines
    assert out.count("\r") == 2 and out.endswith("\n")
    assert "[############------------]  50.0% ep: 2/4 episodes (1 episodes/s, ETA 2s)" in out


def test_bad_totals_raise():
    with pytest.raises(ValueError, match="total must be > 0; got 0"):
        progress.Progress("x", 0)
    with pytest.raises(ValueError, match=r"start must be in \[0, 5\]; got 7"):
        progress.Progress("x", 5, start=7)
