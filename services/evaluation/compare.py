"""Two (or more) evaluations of the same seeded trials, compared trial by trial.

Every trial's initial state is fixed by its seed, so two checkpoints run on the same trials can be
compared in pairs: the trials both solve say nothing about which is better, only the ones exactly
one solves do. Their split is a sign test (exact McNemar): under "no difference" each discordant
trial is a fair coin. At 10-20 trials per task a 6-point gap is often that coin, and this module says
so before a refinement is called a gain (the issue's DAgger bar is +10 points on the same trials).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from services.evaluation.report import (RUN_FILE, SHARD_FREE_KEYS, MergeError, Trial, read_shard, run_differences,
                                        summarize, trial_key)

#: run settings that make two evaluations different experiments rather than two checkpoints on one
#: experiment (the weights are what a comparison is about, so they may differ; the machine may not
#: without a warning: another CPU type can change a trial's outcome, report.machine_info)
COMPARE_FREE_KEYS = (*(k for k in SHARD_FREE_KEYS if k != "machine"), "checkpoint_id", "weights_sha256")


def sign_test_p(only_a: int, only_b: int) -> float:
    """Two-sided exact p of the discordant split ``only_a`` : ``only_b`` under a fair coin (1.0 when none)."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def paired_counts(pairs: list[tuple[Trial, Trial]]) -> dict[str, Any]:
    """Paired outcomes of one task (or of all trials): each run's successes, where they agree and
    disagree, B's gain in points and the sign test on the disagreement."""
    a = sum(x.success for x, _ in pairs)
    b = sum(y.success for _, y in pairs)
    both = sum(x.success and y.success for x, y in pairs)
    only_a, only_b = a - both, b - both
    return {"trials": len(pairs), "a": a, "b": b, "both": both, "only_a": only_a, "only_b": only_b,
            "delta_points": 100.0 * (b - a) / len(pairs) if pairs else float("nan"), "p": sign_test_p(only_a, only_b)}


def pair_trials(a: list[Trial], b: list[Trial]) -> tuple[list[tuple[Trial, Trial]], int, int]:
    """The trials both runs hold (same task, seed and instruction kind), and how many only A or only B ran."""
    index_b = {trial_key(t): t for t in b}
    pairs = [(t, index_b[trial_key(t)]) for t in a if trial_key(t) in index_b]
    return pairs, len(a) - len(pairs), len(b) - len(pairs)


def compare_trials(a: list[Trial], b: list[Trial]) -> dict[str, Any]:
    """Per-task and overall paired counts, the average-task-success gap and its sign test."""
    pairs, only_in_a, only_in_b = pair_trials(a, b)
    if not pairs:
        raise MergeError("the two evaluations share no trial (task, seed, instruction kind): nothing to compare")
    by_task: dict[str, list[tuple[Trial, Trial]]] = defaultdict(list)
    for p in pairs:
        by_task[p[0].task].append(p)
    tasks = {name: {"category": ps[0][0].category, **paired_counts(ps)} for name, ps in sorted(by_task.items())}
    # the results table's measure (the mean over tasks of the success rate), on the paired trials only
    avg_a = summarize([x for x, _ in pairs])["average_task_success"]
    avg_b = summarize([y for _, y in pairs])["average_task_success"]
    return {
        "tasks": tasks,
        "overall": paired_counts(pairs),
        "average_task_success": {"a": avg_a, "b": avg_b, "delta_points": 100 * (avg_b - avg_a)},
        "unpaired": {"only_in_a": only_in_a, "only_in_b": only_in_b},
    }


def settings_differences(run_a: dict[str, Any] | None, run_b: dict[str, Any] | None) -> list[str]:
    """The run settings (delay, resolution, noise, blending, ...) the two evaluations did not share."""
    if run_a is None or run_b is None:
        return [f"a run without {RUN_FILE}: its settings were not checked"]
    return [f"{k}: {run_a.get(k)!r} vs {run_b.get(k)!r}" for k in run_differences(run_a, run_b, COMPARE_FREE_KEYS)]


def compare_dirs(a: Path, b: Path) -> tuple[dict[str, Any], list[str]]:
    """:func:`compare_trials` on two ``egosteer eval --out`` (or ``eval-merge --out``) directories, and
    the settings they differ in."""
    trials_a, run_a = read_shard(a)
    trials_b, run_b = read_shard(b)
    result = compare_trials(trials_a, trials_b)
    result["a"], result["b"] = str(a), str(b)
    result["checkpoints"] = {"a": (run_a or {}).get("checkpoint"), "b": (run_b or {}).get("checkpoint")}
    return result, settings_differences(run_a, run_b)


def _p(x: float) -> str:
    return f"{x:.3f}" if x >= 0.001 else "<0.001"


def compare_markdown(result: dict[str, Any]) -> str:
    """The comparison as a table: each run's successes, the discordant split and its p per task."""
    lines = [f"### A = {result.get('a', 'A')}, B = {result.get('b', 'B')}", "",
             "| task | category | trials | A | B | both | only A | only B | B - A (points) | p (sign test) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in result["tasks"].items():
        lines.append(f"| `{name}` | {r['category']} | {r['trials']} | {r['a']} | {r['b']} | {r['both']} | {r['only_a']} | "
                     f"{r['only_b']} | {r['delta_points']:+.0f} | {_p(r['p'])} |")
    o, avg = result["overall"], result["average_task_success"]
    lines.append(f"| all | | {o['trials']} | {o['a']} | {o['b']} | {o['both']} | {o['only_a']} | {o['only_b']} | "
                 f"{o['delta_points']:+.1f} | {_p(o['p'])} |")
    lines += ["", f"Average task success: A {100 * avg['a']:.1f} %, B {100 * avg['b']:.1f} % "
              f"(**{avg['delta_points']:+.1f} points**); the {o['only_a'] + o['only_b']} trials only one solved split "
              f"{o['only_a']} : {o['only_b']}, p = {_p(o['p'])} under no difference."]
    un = result["unpaired"]
    if un["only_in_a"] or un["only_in_b"]:
        lines.append(f"Not compared: {un['only_in_a']} trials only A ran, {un['only_in_b']} only B ran.")
    return "\n".join(lines) + "\n"


def compare_many(runs: list[tuple[str, list[Trial]]]) -> dict[str, Any]:
    """A table of several evaluations on the trials every one of them ran: per run its successes per
    task, its average task success, and its paired split against the first run (the baseline) with the
    sign test. Why: a session's refinements and their controls are read against one baseline and
    against each other, on exactly the same trials, in one table."""
    if len(runs) < 2:
        raise MergeError("a table needs at least two evaluations")
    keys = set.intersection(*({trial_key(t) for t in trials} for _, trials in runs))
    if not keys:
        raise MergeError("the evaluations share no trial (task, seed, instruction kind): nothing to compare")
    common = [[t for t in trials if trial_key(t) in keys] for _, trials in runs]
    twice = [name for (name, _), c in zip(runs, common) if len(c) != len(keys)]
    if twice:
        raise MergeError(f"{', '.join(twice)} holds a trial twice (task, seed, instruction kind): merge with eval-merge")
    order = {trial_key(t): i for i, t in enumerate(common[0])}
    common = [sorted(c, key=lambda t: order[trial_key(t)]) for c in common]
    base = common[0]
    sums = [summarize(c) for c in common]  # per-task counts and the results table's average
    rows = []
    for (name, trials), c, s in zip(runs, common, sums):
        rows.append({"run": name, "tasks": {task: r["successes"] for task, r in s["tasks"].items()},
                     "successes": sum(t.success for t in c), "trials": len(c),
                     "average_task_success": s["average_task_success"],
                     "vs_baseline": paired_counts(list(zip(base, c))),
                     "not_compared": len(trials) - len(c)})
    trials_per_task = {task: r["trials"] for task, r in sums[0]["tasks"].items()}
    return {"tasks": trials_per_task, "rows": rows, "baseline": runs[0][0]}


def compare_many_dirs(dirs: list[Path]) -> tuple[dict[str, Any], list[str]]:
    """:func:`compare_many` on ``egosteer eval --out`` directories (rows named by the paths as given),
    and every setting a run did not share with the baseline."""
    loaded = [(d, *read_shard(d)) for d in dirs]
    result = compare_many([(str(d), trials) for d, trials, _ in loaded])
    base_run = loaded[0][2]
    warnings = [f"{d} differs from the baseline in {x}" for d, _, run in loaded[1:]
                for x in settings_differences(base_run, run)]
    return result, warnings


def compare_many_markdown(result: dict[str, Any]) -> str:
    """One row per run: successes per task (of that task's trials), the total, the average task
    success and the split against the baseline (trials only the baseline solved : only this run)."""
    tasks = result["tasks"]
    head = " | ".join(f"`{t}` (of {n})" for t, n in tasks.items())
    lines = [f"### {len(result['rows'])} evaluations on the same {sum(tasks.values())} trials "
             f"(baseline: {result['baseline']})", "",
             f"| run | {head} | total | average | vs baseline | p (sign test) |",
             "|" + "---|" * (len(tasks) + 5)]
    for i, r in enumerate(result["rows"]):
        v = r["vs_baseline"]
        split = "baseline" if i == 0 else f"{v['only_a']} : {v['only_b']}"
        p = "" if i == 0 else _p(v["p"])
        cells = " | ".join(str(r["tasks"][t]) for t in tasks)
        lines.append(f"| {r['run']} | {cells} | {r['successes']}/{r['trials']} | "
                     f"{100 * r['average_task_success']:.1f} % | {split} | {p} |")
    left = {r["run"]: r["not_compared"] for r in result["rows"] if r["not_compared"]}
    if left:
        lines += ["", "Not compared (trials not in every run): " + ", ".join(f"{k} {v}" for k, v in left.items()) + "."]
    return "\n".join(lines) + "\n"
