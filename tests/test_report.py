"""The launcher's round report: when is a run complete."""

import pytest

from harvestnet.bus import schemas
from harvestnet.bus.codec import MalformedMessage, decode, encode
from harvestnet.tools.report import RoundReport


def finish(report: RoundReport, r: int) -> None:
    report.on_metrics(
        {"model_version": r + 1, "through_round": r, "values": {"accuracy": 0.5, "target_f1": 0.5}}
    )
    report.on_params({"through_round": r, "version": r + 2, "threshold": 0.5})
    if r >= 0:
        report.on_sampler_round(
            "sampler",
            {"event": "end", "robot": "local", "round": r, "frames": 10, "cached": 1},
        )
        report.on_cache_closed({"round": r, "sampler": "sampler", "items": 1, "targets": 1})


def test_a_run_is_done_when_every_round_has_its_model_theta_and_caches():
    report = RoundReport(rounds=3, samplers=1)
    for r in (-1, 0, 1):
        finish(report, r)
    assert not report.done
    finish(report, 2)
    assert report.done


def test_a_source_that_runs_out_of_rounds_ends_the_run_early():
    report = RoundReport(rounds=5, samplers=1)
    for r in (-1, 0, 1):
        finish(report, r)
    assert not report.done
    report.on_source_round({"event": "end", "round": 1})
    assert not report.done
    report.on_source_round({"event": "done", "round": 1})  # the source had two rounds
    assert report.done


def test_a_fleet_round_counts_each_robot_once_and_is_done_without_a_robot_the_trainer_left_out():
    report = RoundReport(rounds=1, samplers=4)
    finish(report, -1)
    for robot, sampler in (
        ("robot-1", "sampler-robot-1"),
        ("robot-1", "extra-robot-1"),
        ("robot-2", "sampler-robot-2"),
    ):
        report.on_sampler_round(
            sampler,
            {
                "event": "end",
                "robot": robot,
                "round": 0,
                "frames": 10,
                "cached": 1,
                "threshold": 0.5,
                "params_version": 1,
                "model_version": 0,
            },
        )
        report.on_cache_closed({"round": 0, "sampler": sampler, "items": 1, "targets": 1})
    report.on_params({"through_round": 0, "version": 2, "threshold": 0.5})
    report.on_metrics(
        {"model_version": 1, "through_round": 0, "values": {"accuracy": 0.5, "target_f1": 0.5}}
    )
    assert not report.done  # a third robot's sampler has not reported, and the trainer waits for it
    report.on_metrics(
        {
            "model_version": 1,
            "through_round": 0,
            "values": {"accuracy": 0.5, "target_f1": 0.5, "caches_missing": ["sampler-robot-3"]},
        }
    )
    assert report.done
    assert report.seen(0) == 20  # robot-1's two samplers saw the same 10 frames
    assert report.format(0).endswith("without sampler-robot-3")


def test_a_round_whose_robot_markers_never_came_completes_a_moment_after_its_model():
    now = [0.0]
    report = RoundReport(rounds=1, samplers=1, clock=lambda: now[0])
    finish(report, -1)
    report.on_params({"through_round": 0, "version": 2, "threshold": 0.5})
    report.on_metrics(
        {
            "model_version": 1,
            "through_round": 0,
            "values": {  # the caches reached the cloud ...
                "accuracy": 0.5,
                "target_f1": 0.5,
                "labelled": 20,
                "targets_labelled": 2,
            },
        }
    )
    assert not report.done  # ... so the sampler's markers may still be on their way
    now[0] = RoundReport.GRACE_S + 0.1
    assert report.done  # they were lost (a partition): the round is complete all the same
    assert report.format(0).split()[:6] == ["0", "?", "?", "?", "20", "2"]


def test_a_sampler_row_holds_the_markers_typed_values_and_an_older_markers_info():
    report = RoundReport(rounds=2, samplers=1)
    values = dict(cached=3, decided=4, lost=1, threshold=0.25, params_version=2, model_version=1)
    marker = decode(
        encode(schemas.ROUND, robot="local", round=0, event="end", frames=9, **values),
        schemas.ROUND,
    )
    report.on_sampler_round("sampler", marker)
    assert report.rows[0].sampler["sampler"] == {"seen": 9, "robot": "local", **values}
    # a marker from before the typed fields: its values rode in `info` (of the wrong type: left out)
    old = {"event": "end", "robot": "local", "round": 1, "frames": 9}
    report.on_sampler_round("sampler", {**old, "info": {**values, "lost": "one"}})
    assert report.rows[1].sampler["sampler"] == {
        "seen": 9,
        "robot": "local",
        **{k: v for k, v in values.items() if k != "lost"},
    }
    assert schemas.marker_values({**old, "info": "not a map"}) == {}
    assert schemas.marker_values(old) == {}


def test_a_marker_value_of_the_wrong_type_is_refused_on_the_bus():
    payload = encode(schemas.ROUND, robot="local", round=0, event="end", frames=9, cached="3")
    with pytest.raises(MalformedMessage, match="RoundMarker.cached is str"):
        decode(payload, schemas.ROUND)


def test_messages_of_no_round_of_the_run_or_without_scores_leave_the_table_alone():
    """Issue 24: Metrics with empty values for round -1 crashed the launcher's summary (KeyError,
    no report.json); a round far outside the run made rows of its own."""
    report = RoundReport(rounds=2, samplers=1)
    for r in (-1, 0, 1):
        finish(report, r)
    forged = [
        {"model_version": 9, "through_round": -1, "values": {}},
        {"model_version": 9, "through_round": 0, "values": {"accuracy": "high", "target_f1": 2}},
        {"model_version": 9, "through_round": 10**9, "values": {"accuracy": 1, "target_f1": 1}},
    ]
    for msg in forged:
        report.on_metrics(msg)
    report.on_params({"through_round": -7, "version": 99, "threshold": 0.5})
    report.on_cache_closed({"round": 2, "sampler": "sampler", "items": 1, "targets": 1})
    report.on_source_round({"event": "done", "round": -5, "robot": "local", "frames": 0})
    assert report.ignored == 6 and sorted(report.rows) == [-1, 0, 1]
    assert report.rows[-1].metrics["model_version"] == 0, "the real f^0's"
    assert report.done and report.rounds == 2
    assert report.summary()["f1_first"] == 0.5


def test_frames_cached_but_never_written_are_counted_in_the_table():
    """Issue 24, item 2: items a killed cache writer never wrote went unreported."""
    report = RoundReport(rounds=1, samplers=1)
    finish(report, -1)
    finish(report, 0)
    marker = dict(threshold=0.5, params_version=1, model_version=0, cached=5, decided=5)
    report.rows[0].sampler.clear()
    report.on_sampler_round(
        "sampler", {"event": "end", "robot": "local", "round": 0, "frames": 10, **marker}
    )
    assert report.format(0).endswith("   4 cached but not written")  # the cache holds 1 of 5
    assert report.summary()["frames_cached_not_written"] == 4
    report.on_cache_closed({"round": 0, "sampler": "sampler", "items": 5, "targets": 1})
    assert "not written" not in report.format(0)
