"""Ctrl-C and a failing progress callback stop an adjustment after the iteration it is in."""

import signal
import time

import pytest

import krarup
from krarup import cli

DEMO = cli.DEMO


def test_ctrl_c_stops_the_adjustment_after_the_iteration_it_is_in():
    full = len(krarup.adjust(DEMO).trace)
    calls = []

    def progress(entry):
        calls.append(entry)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGINT)
        time.sleep(0.1)  # the waiting thread looks for signals every 20 ms

    with pytest.raises(KeyboardInterrupt):
        krarup.adjust(DEMO, progress=progress)
    assert full > 5
    assert 1 <= len(calls) <= 3 < full


def test_the_module_adjusts_again_after_an_interrupt():
    def progress(entry):
        signal.raise_signal(signal.SIGINT)
        time.sleep(0.1)

    with pytest.raises(KeyboardInterrupt):
        krarup.adjust(DEMO, progress=progress)
    assert krarup.adjust(DEMO).status == "converged"


def test_a_failing_progress_callback_is_raised_and_nothing_is_returned():
    calls = []

    def progress(entry):
        calls.append(entry)
        raise ValueError("the observer gave up")

    with pytest.raises(ValueError, match="the observer gave up"):
        krarup.adjust(DEMO, progress=progress)
    assert len(calls) == 1


def test_the_cli_reports_an_interrupt_and_writes_nothing(tmp_path, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(krarup, "adjust", interrupted)
    out = tmp_path / "out"
    assert cli.main(["adjust", str(DEMO), "--out", str(out), "--quiet"]) == 130
    assert "krarup: interrupted" in capsys.readouterr().err
    assert not out.exists()
