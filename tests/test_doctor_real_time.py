"""`dualtwin doctor --real-time`: a short demo's missed ticks judged as the demo's summary judges them."""

import types

from typer.testing import CliRunner

from dualtwin import doctor
from dualtwin.cli import app
from dualtwin.doctor import check_real_time, format_report


def demo_missing(loop1: float, servo: float):
    """A stand-in for run_demo whose summary missed these shares of loop 1's and the servo's ticks."""
    runs = []

    def run_demo(config):
        runs.append(config)
        summary = types.SimpleNamespace(
            loop1_missed_ratio=loop1, servo_missed_ratio=servo, loop1_p99_ms=0.8125
        )
        return summary, None

    return run_demo, runs


def test_a_machine_that_keeps_both_loops_passes_and_says_what_it_measured():
    run_demo, runs = demo_missing(0.05, 0.001)  # 5 % is still within: the summary warns above it
    check = check_real_time(run_demo)
    assert check.ok and not check.fix and not check.required
    assert check.detail == (
        "a 6 s demo missed 5.0 % of loop 1's ticks (stylus → DT1 p99 0.81 ms) and 0.1 % of the servo loop's"
    )
    assert [config.duration_s for config in runs] == [6.0]
    assert runs[0].device == "spiral" and runs[0].perception is None  # the default demo, no hardware


def test_a_loop_that_misses_more_fails_with_what_it_does_and_what_to_do():
    check = check_real_time(demo_missing(0.064, 0.002)[0])
    assert not check.ok
    assert check.fix == (
        "loop 1 missed over 5 % of its ticks (a missed tick steps DT1 and the stylus's force late): close "
        "other programs or use a faster machine"
    )
    both = check_real_time(demo_missing(0.2, 0.3)[0])
    assert both.fix.startswith(
        "loop 1 missed over 5 % of its ticks (a missed tick steps DT1 and the stylus's"
    )
    assert "late); the servo loop missed over 5 % of its ticks (a missed tick leaves the robot" in both.fix
    assert "→ loop 1 missed over 5 %" in format_report([both])


def test_the_flag_adds_the_check_and_a_slow_machine_is_no_error(monkeypatch):
    run_demo, runs = demo_missing(0.3, 0.0)
    monkeypatch.setattr(doctor, "check_real_time", lambda: check_real_time(run_demo))
    result = CliRunner().invoke(app, ["doctor", "--real-time"])
    assert result.exit_code == 0, result.output  # slow is advice, not a missing requirement
    assert "running a 6 s demo to time the loops" in result.output
    assert (
        "--  real time (loop 1 1 kHz, servo 500 Hz)  a 6 s demo missed 30.0 % of loop 1's ticks"
        in result.output
    )
    assert len(runs) == 1
    runs.clear()
    assert CliRunner().invoke(app, ["doctor"]).exit_code == 0 and runs == []  # not without the flag
    assert "--real-time" in CliRunner().invoke(app, ["doctor", "--help"]).output
