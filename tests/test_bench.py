"""harvestnet-bench: its spec, the topologies it runs, its aggregation, and one small real run; and
the pipeline benchmark's defaults."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from harvestnet import policies, topology
from harvestnet.images import encode_image
from harvestnet.tools.bench import looks as bench_looks
from harvestnet.tools.bench import report as bench_report
from harvestnet.tools.bench import retrain as bench_retrain
from harvestnet.tools.bench import spec as bench_spec


def tree(root, classes):
    for name in classes:
        (root / name).mkdir(parents=True)
        (root / name / "00000_00000.png").write_bytes(
            encode_image(np.zeros((4, 4, 3), np.uint8), "png")
        )


def write(tmp_path, text: str):
    path = tmp_path / "spec.yaml"
    path.write_text(text)
    return path


def test_a_bad_spec_names_its_file_line_and_field(tmp_path):
    path = write(tmp_path, "name: x\nrounds: 2\ncache_size: many\n")
    with pytest.raises(topology.TopologyError) as err:
        bench_spec.load(path)
    assert str(err.value).startswith(f"{path}:3: cache_size: ")
    path = write(tmp_path, "arms: [harvestnet, fifo]\n")
    with pytest.raises(topology.TopologyError, match=r"spec.yaml:1: arms\.1: "):
        bench_spec.load(path)
    path = write(tmp_path, "seeds: [1, 1]\n")
    with pytest.raises(topology.TopologyError, match="seeds: each may appear once"):
        bench_spec.load(path)


def test_targets_by_name_become_the_data_s_class_indices(tmp_path):
    spec, base = bench_spec.load(write(tmp_path, "targets: [road_work]\n"))
    classes = bench_spec.class_names(spec, base)
    assert bench_spec.target_indices(spec, classes) == [3]
    spec, base = bench_spec.load(write(tmp_path, "targets: [road_werk]\n"))
    with pytest.raises(
        ValueError, match=r"no class 'road_werk' in the data \(classes: road, vehicle"
    ):
        bench_spec.target_indices(spec, bench_spec.class_names(spec, base))


def test_a_folder_s_targets_are_its_folder_names(tmp_path):
    tree(tmp_path / "tree", ("cats", "dogs"))
    spec, base = bench_spec.load(
        write(tmp_path, "data: {kind: folder, root: tree}\ntargets: [dogs]\n")
    )
    assert bench_spec.class_names(spec, base) == ("cats", "dogs")
    assert bench_spec.target_indices(spec, bench_spec.class_names(spec, base)) == [1]


def test_every_arm_s_topology_is_valid_and_differs_only_in_the_sampler_s_rule(tmp_path):
    tree(tmp_path / "tree", ("a", "b"))
    (tmp_path / "w.th").write_bytes(b"")
    spec, base = bench_spec.load(
        write(
            tmp_path,
            (
                "data: {kind: folder, root: tree, split: stream, fractions: {bootstrap: .3, test: .2, stream: .5}}\n"
                "targets: [b]\nprevalence: [0.1, 0.0]\ncache_size: 7\ntrainer: {arch: resnet20, weights: w.th}\n"
            ),
        )
    )
    topos = {}
    for arm in bench_spec.ARMS:
        topo = bench_spec.topology_for(
            spec, base, [1], seed=4, arm=arm, storage=tmp_path / arm, endpoint="tcp/127.0.0.1:7999"
        )
        path = tmp_path / f"{arm}.yaml"
        path.write_text(json.dumps(topo))  # JSON is YAML
        loaded = topology.load(path)
        sampler = loaded.stages["sampler"].params
        assert sampler.policy == bench_spec.SAMPLER[arm].get("policy", "threshold")
        assert sampler.fill == (arm in ("harvestnet_fill", "harvestnet_diverse"))
        assert sampler.diverse == (arm in ("harvestnet_diverse", "harvestnet_diverse_explore"))
        assert sampler.explore == (policies.EXPLORE_SHARE if arm.endswith("explore") else 0.0)
        # everything: a reservoir as long as the round keeps every frame
        assert sampler.cache_size == {"no_harvest": 0, "everything": 1500}.get(arm, 7)
        source = loaded.stages["source"].params
        assert source.seed == 4 and source.source.root == tmp_path / "tree"
        assert source.source.targets == [1] and source.source.prevalence == [0.1, 0.0]
        assert loaded.stages["trainer"].params.weights == tmp_path / "w.th"
        topos[arm] = topo
    for topo in topos.values():
        topo["stages"]["sampler"]["params"].pop("policy")
        topo["stages"]["sampler"]["params"].pop("fill")
        topo["stages"]["sampler"]["params"].pop("diverse", None)
        topo["stages"]["sampler"]["params"].pop("explore", None)
        topo["stages"]["sampler"]["params"].pop("cache_size")
        topo.pop("pipeline")
        topo.pop("storage")
    assert all(t == topos["harvestnet"] for t in topos.values())


def fake_run(f1s, cached, targets):
    metrics = [
        {"target_f1": f, "balanced_accuracy": f, "target_recall": f, "accuracy": f, "train_s": 2.0}
        for f in f1s
    ]
    rounds = [
        {
            "seen": 100,
            "cached": c,
            "targets_cached": t,
            "stored_bytes": 10 * c,
            "labelled": c,
            "frames_tapped": 50,
            "frame_bytes": 500,
            "threshold": 0.5,
        }
        for c, t in zip(cached, targets)
    ]
    return {"metrics": metrics, "rounds": rounds}


def test_aggregate_means_sds_ratios_and_costs(tmp_path):
    spec = bench_spec.BenchSpec(
        arms=["harvestnet", "random"], seeds=[0, 1], rounds=2, cache_size=10
    )
    runs = {
        0: {
            "harvestnet": fake_run([0.5, 0.6, 0.8], [10, 6], [8, 6]),
            "random": fake_run([0.5, 0.5, 0.4], [10, 10], [1, 1]),
        },
        1: {
            "harvestnet": fake_run([0.5, 0.7, 0.6], [10, 6], [8, 6]),
            "random": fake_run([0.5, 0.5, 0.6], [10, 10], [1, 1]),
        },
    }
    agg = bench_report.aggregate(spec, runs)
    hn = agg["arms"]["harvestnet"]
    assert hn["scores"]["target_f1"]["mean"] == pytest.approx([0.5, 0.65, 0.7])
    assert hn["scores"]["target_f1"]["sd"] == pytest.approx([0.0, 0.05, 0.1])
    assert agg["ratios"] == {"harvestnet": {"random": pytest.approx(0.7 / 0.5)}}
    # over every round's model (rows 1..): harvestnet (0.6 + 0.8 + 0.7 + 0.6) / 4, random 0.5
    assert hn["mean_target_f1"] == {"mean": pytest.approx(0.675), "sd": pytest.approx(0.025)}
    assert agg["ratios_over_rounds"] == {"harvestnet": {"random": pytest.approx(0.675 / 0.5)}}
    assert hn["cache_fullness"] == pytest.approx(0.8)
    assert hn["target_share_of_cached"] == pytest.approx(28 / 32)
    # everything: every frame seen, its bytes scaled from the tapped share (50 of 100 frames, 500 B)
    assert agg["everything"]["labelled"] == 200 and agg["everything"][
        "stored_bytes"
    ] == pytest.approx(2000)
    assert hn["costs"]["labelled"] == 16 and hn["costs"]["train_s"] == 4.0
    text = bench_report.tables(spec, agg)
    assert "| 1 | 0.700 ± 0.100 | 0.500 ± 0.100 |" in text
    assert "| harvestnet | 0.700 ± 0.100 | 0.675 ± 0.025 |" in text
    assert "| 16 (92.0% less) |" in text


def test_paired_differences_label_efficiency_and_goals():
    """Three seeds of three arms: harvestnet_diverse wins on every seed against random; labels are
    what each round's cache added; the goals are judged on them and on the everything arm."""
    spec = bench_spec.BenchSpec(
        arms=["harvestnet_diverse", "random", "everything"], seeds=[0, 1, 2], rounds=2
    )
    runs = {
        s: {
            "harvestnet_diverse": fake_run([0.5, 0.8 + d, 0.9 + d], [10, 10], [8, 8]),
            "random": fake_run([0.5, 0.5 + d, 0.8 + d], [10, 10], [1, 1]),
            "everything": fake_run([0.5, 0.9, 0.92 + d], [100, 100], [9, 9]),
        }
        for s, d in ((0, 0.0), (1, 0.02), (2, -0.01))
    }
    agg = bench_report.aggregate(spec, runs)
    final = agg["paired"]["harvestnet_diverse"]["random"]["final round"]
    assert (final["wins"], final["n"], final["mean"]) == (3, 3, pytest.approx(0.1))
    assert final["low"] == final["high"] == pytest.approx(0.1)  # the same difference each seed
    tied = bench_report.difference(np.array([0.1, 0.0, -0.1]))
    assert (tied["wins"], tied["ties"], tied["mean"]) == (1, 1, 0.0) and tied["low"] < 0
    over = agg["paired"]["harvestnet_diverse"]["random"]["mean over rounds"]
    assert over["mean"] == pytest.approx(0.2)
    curve = agg["label_curves"]["harvestnet_diverse"]
    assert curve["labels"] == [0, 10, 20]
    assert bench_report.labels_to_reach(curve, 0.8 + 0.01 / 3) == 10
    assert bench_report.labels_to_reach(curve, 0.99) is None
    goals = agg["goals"]["harvestnet_diverse"]
    assert all(g["met"] for name, g in goals.items() if "beats random" in name)
    # 95% of everything's 0.923 is 0.877: reached with 20 of its 200 labels, 10% > 3%: missed
    (everything,) = [g for name, g in goals.items() if "everything" in name]
    assert not everything["met"] and everything["figure"] == "20 labels, 10.0% of 200"
    # random reaches its final 0.803 with 20 labels, harvestnet_diverse with 10: half, not a third
    (third,) = [g for name, g in goals.items() if "random's labels" in name]
    assert not third["met"] and "10 labels against random's 20" in third["figure"]
    text = bench_report.tables(spec, agg)
    assert "| harvestnet_diverse | random | final round | 3 of 3 (0) | +0.100 |" in text
    assert "| 1 | 20: 0.903 | 20: 0.803 | 200: 0.923 |" in text
    assert (
        "| harvestnet_diverse | beats random on every seed, final round | met | won 3 of 3 seeds, "
        "tied 0 |" in text
    )
    sweep = bench_report.sweep_table(spec, {10: agg, 30: agg})
    assert "| 30 | 0.903 | 0.803 | 0.923 | +0.100 [+0.100, +0.100], 3/3 |" in sweep


def test_the_retrained_final_round_is_summed_up_per_arm_only_when_every_run_has_it():
    spec = bench_spec.BenchSpec(
        arms=["harvestnet", "random"], seeds=[0, 1], rounds=1, retrain_seeds=2
    )
    runs = {
        s: {
            "harvestnet": fake_run([0.5, 0.8], [10], [8]),
            "random": fake_run([0.5, 0.4], [10], [1]),
        }
        for s in (0, 1)
    }
    assert bench_report.aggregate(spec, runs)["retrained"] == {}  # none retrained yet
    for s, arms in runs.items():
        arms["harvestnet"]["retrained"] = [{"target_f1": 0.9}, {"target_f1": 0.7 + 0.1 * s}]
        arms["random"]["retrained"] = [
            {"target_f1": 0.6},
            {"target_f1": 0.5},
            {"target_f1": 0.0},
        ]  # a third: unused
    agg = bench_report.aggregate(spec, runs)
    hn = agg["retrained"]["harvestnet"]
    assert np.allclose(hn["per_seed"], [[0.8, 0.9, 0.7], [0.8, 0.9, 0.8]])
    assert hn["mean"] == pytest.approx(4.9 / 6)
    assert hn["sd_over_seeds"] == pytest.approx(np.std([0.8, 2.5 / 3]))
    assert hn["sd_within_seed"] == pytest.approx(
        (np.std([0.8, 0.9, 0.7]) + np.std([0.8, 0.9, 0.8])) / 2
    )
    assert agg["retrained"]["random"]["mean"] == pytest.approx(0.5)
    assert agg["ratios_retrained"] == {"harvestnet": {"random": pytest.approx(4.9 / 6 / 0.5)}}
    assert f"| harvestnet | 0.800 | {4.9 / 6:.3f} |" in bench_report.tables(spec, agg)


def bench_command(out, *flags: str) -> list[str]:
    """harvestnet-bench on the built-in spec, seed 0, into `out`; `flags` say the rest."""
    return [
        sys.executable,
        "-m",
        "harvestnet.tools.bench",
        "docs/examples/bench-builtin.yaml",
        "--seeds",
        "0",
        "--out",
        str(out),
        *flags,
    ]


def test_a_small_bench_runs_every_arm_through_the_pipeline_and_resumes(tmp_path):
    out = tmp_path / "out"
    args = bench_command(
        out,
        "--arms",
        "harvestnet",
        "oracle",
        "--rounds",
        "2",
        "--frames-per-round",
        "300",
        "--set",
        "trainer.epochs_bootstrap=4",
        "--set",
        "trainer.epochs=2",
        "--set",
        "trainer.round_lr=0.0005",
        "--set",
        "d0.per_class=60",
        "--set",
        "test_per_class=40",
    )
    done = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    run = results["runs"]["0"]
    hn, oracle = run["harvestnet"], run["oracle"]
    assert hn["metrics"][0] == oracle["metrics"][0]  # one f^0 for both arms
    assert [r["seen"] for r in hn["rounds"]] == [r["seen"] for r in oracle["rounds"]] == [300, 300]
    assert all(
        r["targets_cached"] == r["cached"] for r in oracle["rounds"]
    )  # the oracle caches targets only
    assert len(hn["metrics"]) == 3 and results["target_indices"] == [3]
    for name in ("report.md", "target_f1.png", "accuracy.png", "score_distributions.png"):
        assert (out / name).stat().st_size > 0
    assert "## Cost (the paper's Table I)" in (out / "report.md").read_text()
    # recall per look: over the looks, weighted by their targets, it is the final model's recall
    recalls, counts = bench_looks.recall_per_look(
        out / "runs" / "seed-0" / "harvestnet" / "topology.yaml"
    )
    assert len(counts) == 6 and sum(counts) == 40
    weighted = sum(r * n for r, n in zip(recalls, counts)) / sum(counts)
    assert weighted == pytest.approx(hn["metrics"][-1]["target_recall"], abs=1e-9)
    rows = bench_looks.table(out).splitlines()[2:]
    assert [row.split(" | ")[0] for row in rows] == ["| harvestnet", "| oracle"]
    # f^0 at lr, every round at round_lr
    assert re.search(
        r"model v0 \(through round -1\): \d+ epochs \(best \d+\) at lr 0.001 ",
        (out / "runs" / "seed-0" / "f0" / "trainer.log").read_text(),
    )
    rounds = re.findall(
        r"model v(\d) \(through round \d\): \d+ epochs \(best \d+\) at lr ([0-9.e-]+) ",
        (out / "runs" / "seed-0" / "harvestnet" / "storage" / "logs" / "trainer.log").read_text(),
    )
    assert rounds == [("1", "0.0005"), ("2", "0.0005")], rounds
    # run again: the finished runs are kept, and retrainings only add to them
    more = subprocess.run(
        args + ["--set", "retrain_seeds=1"], capture_output=True, text=True, timeout=300, cwd=ROOT
    )
    assert more.returncode == 0, more.stdout[-3000:] + more.stderr[-3000:]
    assert more.stdout.count("kept from an earlier run") == 2
    assert more.stdout.count("retraining the final model 1 more time(s)") == 2
    run = json.loads((out / "results.json").read_text())["runs"]["0"]
    assert [len(run[arm]["retrained"]) for arm in ("harvestnet", "oracle")] == [1, 1]
    assert "runs and retrainings" in (out / "report.md").read_text()
    # with the run's own training seed, the retraining is the run's last training again
    own = bench_retrain.retrain_final(
        out / "runs" / "seed-0" / "harvestnet" / "topology.yaml", 1, first=-1
    )
    scores = ("accuracy", "target_f1")
    assert {k: own[0][k] for k in scores} == {k: hn["metrics"][-1][k] for k in scores}


def test_a_budget_sweep_runs_one_bench_per_size_on_one_f0_and_writes_one_table(tmp_path):
    out = tmp_path / "sweep"
    args = bench_command(
        out,
        "--arms",
        "harvestnet_diverse",
        "random",
        "--rounds",
        "1",
        "--frames-per-round",
        "150",
        "--cache-size",
        "3",
        "6",
        "--set",
        "trainer.epochs_bootstrap=2",
        "--set",
        "trainer.epochs=1",
        "--set",
        "d0.per_class=30",
        "--set",
        "test_per_class=20",
    )
    done = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert done.stdout.count("training f^0 on D^0") == 1  # one f^0 for both sizes
    for size in (3, 6):
        results = json.loads((out / f"cache-{size}" / "results.json").read_text())
        assert results["spec"]["cache_size"] == size
        assert [r["cached"] for r in results["runs"]["0"]["random"]["rounds"]] == [size]
    sweep = (out / "sweep.md").read_text()
    assert "| N_cache | harvestnet_diverse | random | harvestnet_diverse − random |" in sweep
    assert re.search(r"^\| 3 \| [0-9.]+ \| [0-9.]+ \| [+-][0-9.]+, [01]/1 \|$", sweep, re.M), sweep
    assert re.search(r"^\| 6 \| ", sweep, re.M) and sweep in done.stdout


def test_runs_are_reused_only_under_the_spec_that_made_them(tmp_path):
    from harvestnet.tools.bench.cli import keep_only_runs_of

    keep_only_runs_of(tmp_path, bench_spec.BenchSpec(seeds=[0], cache_size=10))
    keep_only_runs_of(
        tmp_path, bench_spec.BenchSpec(seeds=[0, 1], arms=["oracle"], cache_size=10)
    )  # more seeds: fine
    with pytest.raises(
        ValueError, match="holds runs of another spec .it differs in cache_size, rounds."
    ):
        keep_only_runs_of(tmp_path, bench_spec.BenchSpec(seeds=[0], cache_size=20, rounds=2))


def test_the_pipeline_bench_runs_the_stages_at_their_own_defaults():
    from harvestnet.stages import frame_source, inference
    from harvestnet.tools.bench import pipeline

    args = pipeline.parser().parse_args([])
    stage, source = inference.Params(), frame_source.Params()
    assert (args.batch_max, args.batch_wait_ms, args.window) == (
        stage.batch_max,
        stage.batch_wait_ms,
        source.window,
    )


@pytest.mark.integration
def test_the_realtime_bench_plays_a_video_through_the_stages_and_reports_every_figure(tmp_path):
    out = tmp_path / "realtime.json"
    args = [
        *("--sizes", "64x48", "--seconds", "2", "--warmup-s", "0.5", "--arch", "small_cnn"),
        *("--shm", "off", "--modes", "camera", "--repeats", "1", "--json", str(out)),
    ]
    done = subprocess.run(
        [sys.executable, "-m", "harvestnet.tools.bench.realtime", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    text = done.stdout
    assert text.startswith("# ") and "load " in text.splitlines()[0]  # the machine line
    assert "\n## 64x48 camera, shm off (load " in text
    for line in (
        "frames/s: sent ",
        "frame -> decision latency: p50 ",
        "   model alone at 32x32, ",
        "goals: 25 fps ",
        "\n## summary\n",
    ):
        assert line in text, text
    assert re.search(r"^\s+64x48\s+camera\s+off\s", text, re.M), text
    (run,) = json.loads(out.read_text())["runs"]
    assert (run["size"], run["mode"], run["shm"]) == ([64, 48], "camera", False)
    stages = {"source", "inference", "sampler", "cache"}
    assert set(run["cpu_ms"]) == stages | {"router + probe (this process)"}
    assert set(run["rss_mb"]) == stages and all(m["VmRSS"] > 0 for m in run["rss_mb"].values())
    assert run["frames"] == 50 and 0 < run["decided"] <= run["sent"] <= run["frames"]
    assert len(run["latency_ms"]) == 2 and run["latency_samples"] > 0
    assert {"video_decode", "jpeg_encode", "jpeg_decode", "predict"} <= set(run["alone"])
    assert {"fps", "dropped", "p99", "non_model", "non_model_core"} <= set(run["goals"])


def test_recall_per_look_is_refused_for_a_stream_without_looks():
    with pytest.raises(ValueError, match="not the built-in scenario"):
        bench_looks.recall_per_look(ROOT / "docs" / "examples" / "gtsrb-road-work.yaml")
