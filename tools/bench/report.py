"""harvestnet-bench's output: per-round tables (mean ± sd over seeds), the final-round ratios, the
paired differences per seed, label efficiency and the goals, the cost table (the paper's Table I),
PNG plots (Figs. 5-7 and F1 against labels) and results.json with every number.

Row "f0" is the model trained on D^0 before any round; row i is the model trained after round i's
cache was labelled, scored on the independent test set.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from harvestnet.tools.bench.spec import BASELINES, HARVESTNET, cache_size

SCORES = (
    ("target_f1", "target F1"),
    ("balanced_accuracy", "balanced accuracy (target vs rest)"),
    ("target_recall", "target recall"),
    ("accuracy", "accuracy (all classes)"),
    # the ROC AUC of conf[target] on the test set: how well the score separates targets, whatever θ
    ("target_auc", "target AUC"),
)
CONFIDENCE = 0.95  # of the paired differences' t intervals
# issue 22's goals for the best HarvestNet arm, read against the everything and random arms
GOAL_SHARE_OF_EVERYTHING_F1 = 0.95
GOAL_SHARE_OF_EVERYTHING_LABELS = 0.03
GOAL_SHARE_OF_RANDOM_LABELS = 1 / 3


def aggregate(spec, runs: dict[int, dict[str, dict]]) -> dict:
    """Per arm: per-row mean/sd of every score over seeds, cache fullness and purity, costs."""
    seeds = sorted(runs)
    arms = {}
    for arm in spec.arms:
        results = [runs[s][arm] for s in seeds]
        rows = len(results[0]["metrics"])
        per_score = {}
        for key, _ in SCORES:
            # None (an AUC with one class in the test set) counts as missing
            values = np.array(
                [[_number(r["metrics"][i].get(key)) for i in range(rows)] for r in results],
                dtype=float,
            )
            per_score[key] = {
                "mean": values.mean(0).tolist(),
                "sd": values.std(0).tolist(),
                "per_seed": values.tolist(),
            }
        cached = np.array([[rd["cached"] for rd in r["rounds"]] for r in results], dtype=float)
        targets = np.array(
            [[rd["targets_cached"] for rd in r["rounds"]] for r in results], dtype=float
        )
        f1 = np.array(per_score["target_f1"]["per_seed"])[:, 1:]  # the models after each round
        arms[arm] = {
            "scores": per_score,
            # within one seed a round's model moved by up to 0.17 F1 from the last (GTSRB), so the final
            # round alone is a noisy read: the mean over every round's model is the steadier one
            "mean_target_f1": {"mean": float(f1.mean()), "sd": float(f1.mean(1).std())},
            "cache_fullness": float(cached.mean() / max(cache_size(spec, arm), 1)),
            "target_share_of_cached": float(targets.sum() / max(cached.sum(), 1)),
            "thresholds": [[rd["threshold"] for rd in r["rounds"]] for r in results],
            "costs": _mean_costs(results),
        }
    final = {arm: a["scores"]["target_f1"]["mean"][-1] for arm, a in arms.items()}
    over_rounds = {arm: a["mean_target_f1"]["mean"] for arm, a in arms.items()}
    # each HarvestNet arm's target F1 over each other arm's: at the final round, and over all rounds
    ratios = _ratios(final)
    ratios_over_rounds = _ratios(over_rounds)
    everything = _mean_costs([runs[s][spec.arms[0]] for s in seeds], everything=True)
    retrained = _retrained(spec, runs)
    curves = {arm: _label_curve(arms[arm], [runs[s][arm] for s in seeds]) for arm in arms}
    return {
        "paired": (paired := _paired(arms, retrained)),
        "label_curves": curves,
        "goals": _goals(paired, curves),
        "seeds": seeds,
        "arms": arms,
        "final_target_f1": final,
        "ratios": ratios,
        "ratios_over_rounds": ratios_over_rounds,
        "everything": everything,
        "retrained": retrained,
        "ratios_retrained": _ratios({a: r["mean"] for a, r in retrained.items()})
        if retrained
        else {},
    }


def _retrained(spec, runs: dict[int, dict[str, dict]]) -> dict:
    """Per arm, the final-round target F1 of each seed's run and its retrainings (retrain.py):
    their mean over everything, the sd of the seeds' means, and the sd within a seed (the
    retraining noise alone, averaged over seeds). {} unless every run has the spec's retrainings."""
    k = spec.retrain_seeds
    if k == 0 or any(
        len(r.get("retrained", [])) < k for arms in runs.values() for r in arms.values()
    ):
        return {}
    out = {}
    for arm in spec.arms:
        f1 = np.array(
            [
                [runs[s][arm]["metrics"][-1]["target_f1"]]
                + [m["target_f1"] for m in runs[s][arm]["retrained"][:k]]
                for s in sorted(runs)
            ]
        )
        out[arm] = {
            "mean": float(f1.mean()),
            "sd_over_seeds": float(f1.mean(1).std()),
            "sd_within_seed": float(f1.std(1).mean()),
            "per_seed": f1.tolist(),
        }
    return out


def _per_seed_f1(arm: dict, retrained: dict | None = None) -> dict[str, np.ndarray]:
    """Each seed's target F1 at the final round and over every round's model (and, with
    retrainings, the final round's mean of the run and its retrainings)."""
    f1 = np.array(arm["scores"]["target_f1"]["per_seed"])
    out = {"final round": f1[:, -1], "mean over rounds": f1[:, 1:].mean(1)}
    if retrained:
        out["final round with its retrainings"] = np.array(retrained["per_seed"]).mean(1)
    return out


def difference(diffs: np.ndarray) -> dict:
    """Paired per-seed differences: how many seeds are won (difference > 0) and tied (0: a small
    test set's F1 takes few values), the mean difference and its t interval (none from one seed)."""
    from scipy import stats  # scikit-learn's dependency: no import cost for the rest of the bench

    n, mean = len(diffs), float(np.mean(diffs))
    half = None
    if n > 1:
        half = float(stats.t.ppf((1 + CONFIDENCE) / 2, n - 1) * np.std(diffs, ddof=1) / np.sqrt(n))
    return {
        "wins": int((diffs > 0).sum()),
        "ties": int((np.abs(diffs) < 1e-9).sum()),
        "n": n,
        "mean": mean,
        "low": None if half is None else mean - half,
        "high": None if half is None else mean + half,
        "per_seed": diffs.tolist(),
    }


def _paired(arms: dict, retrained: dict) -> dict:
    """Per HarvestNet arm and baseline: the per-seed differences of target F1. Every arm of a seed
    shares its stream and f^0, so the difference takes the seed's own luck out."""
    out = {}
    for hn in (a for a in arms if a in HARVESTNET):
        mine = _per_seed_f1(arms[hn], retrained.get(hn))
        out[hn] = {}
        for base in (b for b in BASELINES if b in arms):
            theirs = _per_seed_f1(arms[base], retrained.get(base))
            out[hn][base] = {
                when: difference(mine[when] - theirs[when]) for when in mine if when in theirs
            }
    return out


def _label_curve(arm: dict, results: list[dict]) -> dict:
    """Mean over seeds, per row (f0, then each round's model): the labels spent so far on the
    harvest (D^0, the same for every arm, not counted) and the target F1."""
    labelled = np.array([[rd["labelled"] for rd in r["rounds"]] for r in results], dtype=float)
    spent = np.concatenate([np.zeros((len(results), 1)), labelled.cumsum(1)], axis=1)
    return {"labels": spent.mean(0).tolist(), "target_f1": arm["scores"]["target_f1"]["mean"]}


def labels_to_reach(curve: dict, goal: float) -> float | None:
    """The labels spent by the first model whose mean target F1 reaches `goal`; None: none does."""
    for labels, f1 in zip(curve["labels"], curve["target_f1"]):
        if f1 >= goal - 1e-9:
            return labels
    return None


def _goals(paired: dict, curves: dict) -> dict:
    """Issue 22's goals, per HarvestNet arm: each met or missed, with the figure it was judged on;
    a goal whose reference arm (random, everything) did not run is left out."""
    out = {}
    every = curves.get("everything")
    rand = curves.get("random")
    for hn, against in paired.items():
        goals = {}
        for when, d in against.get("random", {}).items():
            if when != "final round with its retrainings":
                goals[f"beats random on every seed, {when}"] = {
                    "met": d["wins"] == d["n"],
                    "figure": f"won {d['wins']} of {d['n']} seeds, tied {d['ties']}",
                }
        if every is not None:
            goal = GOAL_SHARE_OF_EVERYTHING_F1 * every["target_f1"][-1]
            need, total = labels_to_reach(curves[hn], goal), every["labels"][-1]
            goals[
                f"{GOAL_SHARE_OF_EVERYTHING_F1:.0%} of everything's final F1 ({goal:.3f}) with "
                f"≤ {GOAL_SHARE_OF_EVERYTHING_LABELS:.0%} of its labels"
            ] = {
                "met": need is not None and need <= GOAL_SHARE_OF_EVERYTHING_LABELS * total,
                "figure": "not reached"
                if need is None
                else f"{need:,.0f} labels, {need / total:.1%} of {total:,.0f}",
            }
        if rand is not None:
            goal = rand["target_f1"][-1]
            need, theirs = labels_to_reach(curves[hn], goal), labels_to_reach(rand, goal)
            goals[f"≤ 1/3 of random's labels to reach random's final F1 ({goal:.3f})"] = {
                "met": need is not None and need <= GOAL_SHARE_OF_RANDOM_LABELS * theirs,
                "figure": "not reached"
                if need is None
                else f"{need:,.0f} labels against random's {theirs:,.0f}"
                + (f" ({need / theirs:.2f}x)" if theirs else ""),
            }
        out[hn] = goals
    return out


def _ratios(f1: dict[str, float]) -> dict[str, dict[str, float | None]]:
    return {
        hn: {other: f1[hn] / f if f > 0 else None for other, f in f1.items() if other != hn}
        for hn in f1
        if hn in HARVESTNET
    }


def _number(value) -> float:
    return float("nan") if value is None else float(value)


def _mean_costs(results: list[dict], everything: bool = False) -> dict:
    def total(r, key):
        return sum(rd[key] for rd in r["rounds"])

    costs = []
    for r in results:
        seen = total(r, "seen")
        # the frames' bytes as the tap saw them, scaled by the share it caught (it joins at start-up)
        tapped = total(r, "frames_tapped")
        frame_bytes = total(r, "frame_bytes") * seen / tapped if tapped else float("nan")
        if everything:
            costs.append(
                {
                    "seen": seen,
                    "cached": seen,
                    "uploaded_bytes": frame_bytes,
                    "labelled": seen,
                    "stored_bytes": frame_bytes,
                    "train_s": float("nan"),
                }
            )
        else:
            costs.append(
                {
                    "seen": seen,
                    "cached": total(r, "cached"),
                    "uploaded_bytes": total(r, "stored_bytes"),
                    "labelled": total(r, "labelled"),
                    "stored_bytes": total(r, "stored_bytes"),
                    "train_s": sum(m["train_s"] for m in r["metrics"][1:]),
                }
            )
    return {k: float(np.mean([c[k] for c in costs])) for k in costs[0]}


def _pm(mean: float, sd: float, seeds: int) -> str:
    return f"{mean:.3f} ± {sd:.3f}" if seeds > 1 else f"{mean:.3f}"


def tables(spec, agg: dict) -> str:
    arms, n = spec.arms, len(agg["seeds"])
    rows = len(agg["arms"][arms[0]]["scores"]["target_f1"]["mean"])
    labels = ["f0"] + [str(i) for i in range(rows - 1)]
    out = [
        f"# harvestnet-bench: {spec.name}",
        "",
        f"{n} seed(s) {agg['seeds']}, {spec.rounds} rounds × {spec.frames_per_round} frames, "
        f"N_cache {spec.cache_size}, score {spec.score}, targets {spec.targets}. Scores on the independent test "
        "set; row i: the model trained after round i (f0: on D^0 only)"
        + (", mean ± sd over seeds." if n > 1 else "."),
    ]
    for key, title in SCORES:
        out += [
            "",
            f"## {title}",
            "",
            "| round | " + " | ".join(arms) + " |",
            "|---" * (len(arms) + 1) + "|",
        ]
        for i, label in enumerate(labels):
            cells = [
                _pm(
                    agg["arms"][a]["scores"][key]["mean"][i],
                    agg["arms"][a]["scores"][key]["sd"][i],
                    n,
                )
                for a in arms
            ]
            out.append(f"| {label} | " + " | ".join(cells) + " |")
    out += [
        "",
        "## Target F1: the final round, and the mean over every round's model",
        "",
        "| arm | final round | mean over rounds 0.." + str(rows - 2) + " |",
        "|---|---|---|",
    ]
    for a in arms:
        f1, mean = agg["arms"][a]["scores"]["target_f1"], agg["arms"][a]["mean_target_f1"]
        out.append(
            f"| {a} | {_pm(f1['mean'][-1], f1['sd'][-1], n)} | {_pm(mean['mean'], mean['sd'], n)} |"
        )
    if agg["retrained"]:
        k = spec.retrain_seeds
        out += [
            "",
            f"## Target F1, final round: each run's model and {k} retraining(s) of it",
            "",
            f"The last model trained again {k} time(s) from the same previous model on the same data, other "
            "training seeds (tools/bench/retrain.py). Within a seed: the retraining noise alone.",
            "",
            "| arm | the runs | runs and retrainings | sd over seeds | sd within a seed |",
            "|---|---|---|---|---|",
        ]
        for a in arms:
            r, f1 = agg["retrained"][a], agg["arms"][a]["scores"]["target_f1"]
            out.append(
                f"| {a} | {f1['mean'][-1]:.3f} | {r['mean']:.3f} | {r['sd_over_seeds']:.3f} | "
                f"{r['sd_within_seed']:.3f} |"
            )
    for key, title in (
        ("ratios", "Final round"),
        ("ratios_over_rounds", "Mean over rounds"),
        ("ratios_retrained", "Final round with its retrainings"),
    ):
        if agg[key]:
            out += [
                "",
                f"## {title}: each HarvestNet arm's target F1 over each arm's",
                "",
                "| arm | " + " | ".join(f"/ {a}" for a in arms) + " |",
                "|---" * (len(arms) + 1) + "|",
            ]
            for hn, over in agg[key].items():
                cells = [
                    "" if a == hn else "-" if over[a] is None else f"{over[a]:.2f}" for a in arms
                ]
                out.append(f"| {hn} | " + " | ".join(cells) + " |")
    out += _paired_table(agg) + _label_table(spec, agg) + _goal_table(agg)
    out += [
        "",
        "## The caches",
        "",
        "| arm | cache fullness | true targets among cached | θ per round (seed "
        f"{agg['seeds'][0]}) |",
        "|---|---|---|---|",
    ]
    for a in arms:
        info = agg["arms"][a]
        thetas = ", ".join(f"{t:.3g}" for t in info["thresholds"][0]) if a in HARVESTNET else "-"
        out.append(
            f"| {a} | {info['cache_fullness']:.0%} | {info['target_share_of_cached']:.0%} | {thetas} |"
        )
    every = agg["everything"]
    out += [
        "",
        "## Cost (the paper's Table I), mean per run",
        "",
        "| arm | frames seen | cached | uploaded | labelled | stored | training time |",
        "|---|---|---|---|---|---|---|",
        f"| all frames seen (counted) | {every['seen']:,.0f} | {every['cached']:,.0f} | "
        f"{_mb(every['uploaded_bytes'])} | {every['labelled']:,.0f} | {_mb(every['stored_bytes'])} | "
        "- |",
    ]
    for a in arms:
        c = agg["arms"][a]["costs"]
        out.append(
            f"| {a} | {c['seen']:,.0f} | {c['cached']:,.0f} | {_mb(c['uploaded_bytes'])} | "
            f"{c['labelled']:,.0f} ({1 - c['labelled'] / every['labelled']:.1%} less) | "
            f"{_mb(c['stored_bytes'])} ({1 - c['stored_bytes'] / every['stored_bytes']:.1%} less) | "
            f"{c['train_s']:.0f} s |"
        )
    return "\n".join(out) + "\n"


def _paired_table(agg: dict) -> list[str]:
    if not any(agg["paired"].values()):
        return []
    out = [
        "",
        "## Paired differences of target F1, per seed",
        "",
        "Every arm of a seed sees the same stream and starts from the same f^0, so each seed's "
        f"difference is the fair comparison: seeds won, and the mean difference with its "
        f"{CONFIDENCE:.0%} t interval.",
        "",
        "| arm | against | when | seeds won (tied) | mean difference | interval |",
        "|---|---|---|---|---|---|",
    ]
    for hn, against in agg["paired"].items():
        for base, whens in against.items():
            for when, d in whens.items():
                interval = "-" if d["low"] is None else f"{d['low']:+.3f} to {d['high']:+.3f}"
                out.append(
                    f"| {hn} | {base} | {when} | {d['wins']} of {d['n']} ({d['ties']}) | "
                    f"{d['mean']:+.3f} | "
                    f"{interval} |"
                )
    return out


def _label_table(spec, agg: dict) -> list[str]:
    curves = agg["label_curves"]
    rows = len(next(iter(curves.values()))["labels"])
    out = [
        "",
        "## Label efficiency: labels spent on the harvest so far, and the target F1 they bought",
        "",
        "Mean over seeds; D^0's labels, the same for every arm, are not counted. "
        "(target_f1_per_label.png plots it.)",
        "",
        "| round | " + " | ".join(spec.arms) + " |",
        "|---" * (len(spec.arms) + 1) + "|",
    ]
    for i in range(rows):
        cells = [
            f"{curves[a]['labels'][i]:,.0f}: {curves[a]['target_f1'][i]:.3f}" for a in spec.arms
        ]
        out.append(f"| {'f0' if i == 0 else i - 1} | " + " | ".join(cells) + " |")
    goals = []
    if "random" in curves:
        goals.append(("random's final F1", curves["random"]["target_f1"][-1]))
    if "everything" in curves:
        goals.append(
            (
                f"{GOAL_SHARE_OF_EVERYTHING_F1:.0%} of everything's",
                GOAL_SHARE_OF_EVERYTHING_F1 * curves["everything"]["target_f1"][-1],
            )
        )
    if goals:
        out += [
            "",
            "Labels each arm spent by its first model (mean over seeds) that reached:",
            "",
            "| arm | " + " | ".join(f"{name} ({goal:.3f})" for name, goal in goals) + " |",
            "|---" * (len(goals) + 1) + "|",
        ]
        for a in spec.arms:
            cells = []
            for _, goal in goals:
                need = labels_to_reach(curves[a], goal)
                cells.append("not reached" if need is None else f"{need:,.0f}")
            out.append(f"| {a} | " + " | ".join(cells) + " |")
    return out


def _goal_table(agg: dict) -> list[str]:
    if not any(agg["goals"].values()):
        return []
    final = agg["final_target_f1"]
    best = max(agg["goals"], key=lambda a: final[a])
    out = [
        "",
        "## Goals (issue 22)",
        "",
        f"The best HarvestNet arm by final target F1: {best}.",
        "",
        "| arm | goal | met | measured |",
        "|---|---|---|---|",
    ]
    for hn, goals in agg["goals"].items():
        for goal, g in goals.items():
            out.append(f"| {hn} | {goal} | {'met' if g['met'] else 'missed'} | {g['figure']} |")
    return out


def _mb(n: float) -> str:
    return f"{n / 1e6:.2f} MB"


def plots(out: Path, spec, agg: dict, runs: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")  # files only: no screen
    import matplotlib.pyplot as plt

    written = []
    for key, title in SCORES[:1] + SCORES[3:4]:
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for a in spec.arms:
            s = agg["arms"][a]["scores"][key]
            x = np.arange(len(s["mean"]))
            ax.plot(x, s["mean"], marker="o", label=a, linewidth=2.5 if a in HARVESTNET else 1.5)
            ax.fill_between(
                x, np.subtract(s["mean"], s["sd"]), np.add(s["mean"], s["sd"]), alpha=0.15
            )
        ax.set_xticks(x, ["f0"] + [str(i) for i in range(len(x) - 1)])
        ax.set_xlabel("round (model trained after it)")
        ax.set_ylabel(title)
        ax.set_title(f"{spec.name}: {title}, {len(agg['seeds'])} seed(s)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        path = out / f"{key}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    written.append(_label_efficiency(out, spec, agg, plt))
    adaptive = [a for a in spec.arms if a in HARVESTNET]
    if adaptive:
        written.append(
            _score_distributions(out, spec, adaptive[0], runs[agg["seeds"][0]][adaptive[0]], plt)
        )
    return written


def _label_efficiency(out: Path, spec, agg: dict, plt) -> Path:
    """Target F1 against the labels spent on the harvest so far (the paper's accuracy per label)."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for a in spec.arms:
        curve = agg["label_curves"][a]
        ax.plot(
            curve["labels"],
            curve["target_f1"],
            marker="o",
            label=a,
            linewidth=2.5 if a in HARVESTNET else 1.5,
        )
    # symlog: f0 at 0 labels, and the everything arm a hundred times further out
    ax.set_xscale("symlog", linthresh=max(spec.cache_size, 1))
    ax.set_xlabel("labels spent on the harvest so far (mean over seeds)")
    ax.set_ylabel("target F1")
    ax.set_title(f"{spec.name}: target F1 per label, {len(agg['seeds'])} seed(s)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = out / "target_f1_per_label.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _score_distributions(out: Path, spec, arm: str, run: dict, plt) -> Path:
    """Fig. 5: per round, the score of target and other frames, with the θ the robot used."""
    rounds = run["rounds"]
    cols = min(3, len(rounds))
    rows = -(-len(rounds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, rd in zip(axes.flat, rounds):
        scores, target = np.array(rd["scores"], dtype=float), np.array(rd["is_target"], dtype=bool)
        finite = np.isfinite(scores)
        bins = (
            np.linspace(np.nanmin(scores[finite]), np.nanmax(scores[finite]), 31)
            if finite.any()
            else 30
        )
        ax.hist(scores[finite & ~target], bins=bins, alpha=0.6, label="other", density=True)
        if (finite & target).any():
            ax.hist(scores[finite & target], bins=bins, alpha=0.6, label="target", density=True)
        ax.axvline(rd["threshold"], color="k", linestyle="--", label=f"θ = {rd['threshold']:.3g}")
        ax.set_title(
            f"{arm}, round {rd['round']}: {int(target.sum())} targets of {len(target)}", fontsize=9
        )
        ax.set_xlabel(spec.score)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(rounds) :]:
        ax.axis("off")
    fig.tight_layout()
    path = out / "score_distributions.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write(out: Path, spec, targets: list[int], classes, runs: dict) -> str:
    agg = aggregate(spec, runs)
    text = tables(spec, agg)
    (out / "report.md").write_text(text)
    pngs = plots(out, spec, agg, runs)
    slim = {
        s: {
            a: {k: v for k, v in r.items() if k != "rounds"}
            | {
                "rounds": [
                    {
                        k: v
                        for k, v in rd.items()
                        if k not in ("scores", "is_target", "score_cached")
                    }
                    for rd in r["rounds"]
                ]
            }
            for a, r in arms.items()
        }
        for s, arms in runs.items()
    }
    (out / "results.json").write_text(
        json.dumps(
            {
                "spec": json.loads(spec.model_dump_json()),
                "target_indices": targets,
                "classes": list(classes) if classes else None,
                "summary": agg,
                "runs": slim,
            },
            indent=1,
        )
    )
    return (
        text
        + "\nplots: "
        + ", ".join(str(p) for p in pngs)
        + f"\nevery number: {out / 'results.json'}"
    )


def sweep_table(spec, summaries: dict[int, dict]) -> str:
    """A budget sweep in one table: per N_cache, each arm's final target F1 (mean over seeds) and
    each HarvestNet arm's paired difference from random: where the advantage holds, where it
    vanishes."""
    arms = spec.arms
    pairs = [hn for hn in arms if hn in HARVESTNET and "random" in arms]
    out = [
        f"# harvestnet-bench budget sweep: {spec.name}",
        "",
        f"N_cache {', '.join(map(str, summaries))}; {len(spec.seeds)} seed(s) {spec.seeds}, "
        f"{spec.rounds} rounds × {spec.frames_per_round} frames. Final-round target F1, mean over "
        "seeds; a difference is paired per seed, with seeds won and its "
        f"{CONFIDENCE:.0%} t interval. Each N_cache's report: cache-N/report.md.",
        "",
        "| N_cache | " + " | ".join(arms + [f"{hn} − random" for hn in pairs]) + " |",
        "|---" * (len(arms) + len(pairs) + 1) + "|",
    ]
    for size, agg in summaries.items():
        cells = [f"{agg['final_target_f1'][a]:.3f}" for a in arms]
        for hn in pairs:
            d = agg["paired"][hn]["random"]["final round"]
            interval = "" if d["low"] is None else f" [{d['low']:+.3f}, {d['high']:+.3f}]"
            cells.append(f"{d['mean']:+.3f}{interval}, {d['wins']}/{d['n']}")
        out.append(f"| {size} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def write_sweep(out: Path, spec, folders: list[Path]) -> str:
    summaries = {}
    for folder in folders:
        saved = json.loads((folder / "results.json").read_text())
        summaries[saved["spec"]["cache_size"]] = saved["summary"]
    text = sweep_table(spec, summaries)
    (out / "sweep.md").write_text(text)
    return text + f"\nwritten to {out / 'sweep.md'}"
