"""The launcher's round report: when is a run complete."""
from harvestnet.tools.report import RoundReport


def finish(report: RoundReport, r: int) -> None:
    report.on_metrics({"model_version": r + 1, "through_round": r, "values": {"accuracy": 0.5, "target_f1": 0.5}})
    report.on_params({"through_round": r, "version": r + 2, "threshold": 0.5})
    if r >= 0:
        report.on_sampler_round("sampler", {"event": "end", "round": r, "frames": 10, "info": {"cached": 1}})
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
