"""vio.progress: a log line every few seconds off a terminal, never carriage returns."""

from __future__ import annotations

import logging

import pytest

from vio import progress as P


def test_off_terminal_logs_lines_at_the_interval(monkeypatch, caplog, capsys):
    clock = [100.0]
    monkeypatch.setattr(P.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(P, "is_terminal", lambda: False)
    caplog.set_level(logging.INFO, logger="vio.progress")
    with P.Progress(total=100, desc="matching", unit="pair", interval_s=5.0) as bar:
        for _ in range(100):
            clock[0] += 0.25          # 4 pairs/s: 25 s in all -> lines at 5, 10, 15, 20, 25 s
            bar.update(1)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 6            # 5 interval lines + the closing one
    assert lines[0] == "matching: 20/100 (20 %), 4.0 pair/s, ETA 20 s"
    assert lines[-1].endswith("done in 25 s")
    err = capsys.readouterr().err
    assert "\r" not in err


def test_disabled_is_silent_but_counts(caplog):
    caplog.set_level(logging.INFO, logger="vio.progress")
    bar = P.Progress(total=3, desc="x", enabled=False, interval_s=0.0)
    bar.update(3)
    bar.close()
    assert bar.n == 3 and not caplog.records


@pytest.mark.parametrize(("s", "text"), [(0, "0 s"), (59.4, "59 s"), (240, "4 min 0 s"), (3900, "1 h 05 min"),
                                         (float("nan"), "?")])
def test_format_duration(s, text):
    assert P.format_duration(s) == text
