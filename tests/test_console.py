import subprocess
import sys

import pytest

from harvestnet.tools import console
from harvestnet.tools.report import RoundReport

STAGE_INFO = "04:00:09.126 cache                INFO  stopping: SIGINT"
STAGE_WARNING = "04:00:09.126 a-long-stage-name WARNING holding at frame 3"


def test_quiet_keeps_warnings_errors_and_what_is_not_a_log_line():
    assert console.level_of(STAGE_INFO) == "INFO"
    assert console.level_of(STAGE_WARNING) == "WARNING"
    assert console.level_of("Traceback (most recent call last):") is None
    assert not console.shown(STAGE_INFO, quiet=True) and console.shown(STAGE_INFO, quiet=False)
    assert console.shown(STAGE_WARNING, quiet=True)
    assert console.shown('  File "x.py", line 3', quiet=True)


def test_colour_marks_warnings_and_errors_only_and_no_color_turns_it_off(monkeypatch):
    assert console.coloured(STAGE_INFO) == STAGE_INFO
    assert console.coloured(STAGE_WARNING) == f"\033[33m{STAGE_WARNING}\033[0m"
    assert console.coloured("[launch] error: x").startswith("\033[31m")

    class Tty:
        def isatty(self):
            return True

    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setenv("TERM", "xterm")
    assert console.colour_wanted(Tty())
    monkeypatch.setenv("NO_COLOR", "1")
    assert not console.colour_wanted(Tty())


def test_the_table_is_every_printed_row_in_order():
    report = RoundReport(rounds=2, samplers=1)
    for r in (-1, 0):
        report.on_metrics(
            {
                "through_round": r,
                "model_version": r + 1,
                "values": {"accuracy": 0.5, "target_f1": 0.25},
            }
        )
        report.on_params({"through_round": r, "version": r + 2, "threshold": 0.5})
    report.on_sampler_round(
        "sampler",
        {
            "event": "end",
            "round": 0,
            "frames": 9,
            "robot": "local",
            "model_version": 0,
            "params_version": 1,
            "threshold": 0.5,
        },
    )
    report.on_cache_closed({"round": 0, "sampler": "sampler", "items": 3, "targets": 2})
    assert report.new_lines() and report.table() == [report.format(-1), report.format(0)]


@pytest.mark.parametrize("tool", ["launch", "tap", "dataset", "doctor", "replay"])
def test_every_tool_says_its_version(tool):
    done = subprocess.run(
        [sys.executable, "-m", f"harvestnet.tools.{tool}", "--version"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0 and done.stdout.strip() == f"harvestnet-{tool} {console.version()}"
