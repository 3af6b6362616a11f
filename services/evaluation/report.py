"""Trial records and the results tables (per task and per category, like the paper's tables)."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Trial:
    task: str
    category: str
    seed: int
    success: bool
    progress: float
    time_to_success_s: float | None
    reason: str  # success | timeout | failure | error
    instruction: str = ""
    instruction_kind: str = "template"  # template | unseen_paraphrase
    right_object: bool | None = None  # None: the scene had no look-alike to confuse
    wrong_objects_moved: list[str] = field(default_factory=list)
    error: str = ""
    interventions: int = 0
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs) if xs else float("nan")


def summarize(trials: list[Trial]) -> dict[str, Any]:
    """Success rate per task and per category, average progress, time to success, steerability."""
    by_task: dict[str, list[Trial]] = defaultdict(list)
    for t in trials:
        by_task[t.task].append(t)

    def block(ts: list[Trial]) -> dict[str, Any]:
        succ = [t for t in ts if t.success]
        steer = [t.right_object for t in succ if t.right_object is not None]
        return {
            "trials": len(ts),
            "successes": len(succ),
            "success_rate": len(succ) / len(ts) if ts else float("nan"),
            "avg_progress": _mean([t.progress for t in ts]),
            "time_to_success_s": _mean([t.time_to_success_s for t in succ if t.time_to_success_s is not None]),
            "right_object_rate": _mean([float(x) for x in steer]) if steer else None,
            "right_object_scored": len(steer),  # successes whose scene had a look-alike
            "errors": sum(t.reason == "error" for t in ts),
            # the instructed palm's closest approach to the target over the trial (tasks with one target)
            "closest_approach_m": _mean(reach) if (reach := [t.extra["closest_approach_m"] for t in ts
                                                             if "closest_approach_m" in t.extra]) else None,
            # checkpoints with an act point: its distance (head image px) from the true one, per trial mean
            "pointer_error_px": _mean(pe) if (pe := [t.extra["pointer_error_px"] for t in ts
                                                     if "pointer_error_px" in t.extra]) else None,
            "pointer_within_16px": _mean(pw) if (pw := [t.extra["pointer_within_16px"] for t in ts
                                                        if "pointer_within_16px" in t.extra]) else None,
        }

    tasks = {name: {"category": ts[0].category, **block(ts)} for name, ts in sorted(by_task.items())}
    cats: dict[str, list[Trial]] = defaultdict(list)
    for t in trials:
        cats[t.category].append(t)
    categories = {c: block(ts) for c, ts in sorted(cats.items())}
    unseen = [t for t in trials if t.instruction_kind == "unseen_paraphrase"]
    return {
        "execution": execution(trials),
        "tasks": tasks,
        "categories": categories,
        "overall": block(trials),
        "average_task_success": _mean([v["success_rate"] for v in tasks.values()]),
        "unseen_paraphrases": block(unseen) if unseen else None,
    }


def execution(trials: list[Trial]) -> dict[str, Any] | None:
    """Pauses and chunk-seam jerk pooled over all trials (the RTC ablation's two measures)."""
    ex = [t.extra["execution"] for t in trials if isinstance(t.extra.get("execution"), dict)]
    if not ex:
        return None
    tot = {k: sum(e.get(k, 0) for e in ex) for k in ("steps", "pauses", "boundary_sum", "boundary_n", "inside_sum", "inside_n")}
    jb = tot["boundary_sum"] / tot["boundary_n"] if tot["boundary_n"] else float("nan")
    ji = tot["inside_sum"] / tot["inside_n"] if tot["inside_n"] else float("nan")
    return {"policy_steps": tot["steps"], "pauses": tot["pauses"],
            "pause_rate": tot["pauses"] / tot["steps"] if tot["steps"] else float("nan"),
            "jerk_boundary": jb, "jerk_inside": ji, "jerk_ratio": jb / ji if ji and not math.isnan(ji) else float("nan"),
            # every window pooled: blending moves jerk from the seam into the chunk, this says whether it also removes it
            "jerk_all": ((tot["boundary_sum"] + tot["inside_sum"]) / (tot["boundary_n"] + tot["inside_n"])
                         if tot["boundary_n"] + tot["inside_n"] else float("nan"))}


def _pct(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f}%"


def _num(x: float | None, fmt: str = "{:.1f}") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def _steer(r: dict[str, Any]) -> str:
    """Right-object rate with its count: a rate over 2 scored successes says less than one over 20."""
    n = r.get("right_object_scored")
    if r["right_object_rate"] is None or not n:
        return _pct(r["right_object_rate"])
    return f"{_pct(r['right_object_rate'])} ({round(r['right_object_rate'] * n)}/{n})"


def markdown(summary: dict[str, Any], title: str = "Evaluation") -> str:
    lines = [f"### {title}", "", "| task | category | success | avg progress | closest reach (cm) | time to success (s) "
             "| right object | errors |", "|---|---|---|---|---|---|---|---|"]
    for name, r in summary["tasks"].items():
        reach = r.get("closest_approach_m")
        lines.append(f"| `{name}` | {r['category']} | {r['successes']}/{r['trials']} ({_pct(r['success_rate'])}) | "
                     f"{_pct(r['avg_progress'])} | {_num(None if reach is None else 100 * reach)} | "
                     f"{_num(r['time_to_success_s'])} | {_steer(r)} | {r['errors']} |")
    if any(r.get("pointer_error_px") is not None for r in summary["tasks"].values()):
        lines += ["", "| task | act point error (px) | chunks within 16 px |", "|---|---|---|"]
        for name, r in summary["tasks"].items():
            lines.append(f"| `{name}` | {_num(r.get('pointer_error_px'))} | {_pct(r.get('pointer_within_16px'))} |")
    lines += ["", "| category | success | avg progress |", "|---|---|---|"]
    for c, r in summary["categories"].items():
        lines.append(f"| {c} | {_pct(r['success_rate'])} ({r['successes']}/{r['trials']}) | {_pct(r['avg_progress'])} |")
    o = summary["overall"]
    lines += ["", f"Average task success: **{_pct(summary['average_task_success'])}**; overall {o['successes']}/{o['trials']}; "
              f"right object when successful: {_steer(o)}."]
    ex = summary.get("execution")
    if ex:
        lines.append(f"Execution: {ex['pauses']} pauses in {ex['policy_steps']} policy steps; wrist jerk at chunk seams "
                     f"{_num(ex['jerk_boundary'])} vs inside chunks {_num(ex['jerk_inside'])} m/s^3 "
                     f"(ratio {_num(ex['jerk_ratio'], '{:.2f}')}; all windows {_num(ex.get('jerk_all', float('nan')))}).")
    if summary.get("unseen_paraphrases"):
        u = summary["unseen_paraphrases"]
        lines.append(f"Unseen paraphrases: {_pct(u['success_rate'])} ({u['successes']}/{u['trials']}).")
    return "\n".join(lines) + "\n"


def write(out_dir: Path, trials: list[Trial], summary: dict[str, Any], title: str = "Evaluation") -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / "results.json"
    md = out_dir / "results.md"
    js.write_text(json.dumps({"summary": summary, "trials": [asdict(t) for t in trials]}, indent=1, default=str))
    md.write_text(markdown(summary, title))
    return js, md


# ---- shards of one evaluation (several processes or machines, each a slice of the tasks or seeds) ----

RUN_FILE = "run.json"
#: what may differ between shards of one evaluation (``workers``: how many processes ran it, which does
#: not change a result; services/evaluation/parallel.py; ``machine``: shards may run on several
#: machines, but a merge warns when their CPUs differ, see :func:`machine_info`)
SHARD_FREE_KEYS = ("tasks", "trials", "seed0", "checkpoint", "shards", "workers", "machine")


def machine_info() -> dict[str, Any]:
    """What a trial's outcome can depend on besides (checkpoint, task, seed): the CPU and the kernels
    torch dispatches to on it, and the library versions. Why: on one machine every trial is bit-identical
    whatever the order or the process; across CPU types the floating-point results differ in the last
    bits, and contact-rich trials diverge from there (benchmarks/README.md, session 28: the served
    policy's `lift_box` 11/20 on session 28's machine, an AMD EPYC with AVX2 kernels, and 15/20 on session 23's)."""
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info: dict[str, Any] = {"cpu": cpu}
    try:
        import torch

        info["torch"] = torch.__version__
        info["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 - a record, not a requirement
        pass
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except Exception:  # noqa: BLE001
        pass
    return info


class MergeError(ValueError):
    """Shards that are not slices of one evaluation (other settings or weights, or one trial with two outcomes)."""


def trial_line(t: Trial) -> str:
    """One ``trials.jsonl`` line: what ``egosteer eval`` appends as each trial ends and what :func:`read_shard` reads."""
    return json.dumps(asdict(t), default=str) + "\n"


def write_run(out_dir: Path, run: dict[str, Any]) -> Path:
    """``OUT/run.json``: the settings and weights of an evaluation (or of merged shards)."""
    p = Path(out_dir) / RUN_FILE
    p.write_text(json.dumps(run, indent=1, default=str) + "\n")
    return p


def read_shard(directory: Path) -> tuple[list[Trial], dict[str, Any] | None]:
    """The trials of an ``egosteer eval --out`` directory and its run settings (``None`` for a directory
    written before ``run.json`` existed). Reads ``trials.jsonl``, so an evaluation that died counts what it finished."""
    log = Path(directory) / "trials.jsonl"
    if not log.is_file():
        raise MergeError(f"{directory}: no trials.jsonl (not an `egosteer eval --out` directory)")
    names = set(Trial.__dataclass_fields__)
    trials = []
    lines = log.read_text().splitlines()
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            # the last line of an evaluation killed mid-write; anything earlier is damage worth stopping for
            if i == len(lines):
                break
            raise MergeError(f"{log}:{i}: not a JSON trial record")
        trials.append(Trial(**{k: v for k, v in rec.items() if k in names}))
    run_path = Path(directory) / RUN_FILE
    return trials, (json.loads(run_path.read_text()) if run_path.is_file() else None)


def trial_key(t: Trial) -> tuple:
    """What makes two trial records the same trial: its initial state (task, seed) and instruction kind."""
    return (t.task, t.seed, t.instruction_kind)


def run_differences(a: dict[str, Any], b: dict[str, Any], free: tuple[str, ...] = SHARD_FREE_KEYS) -> list[str]:
    """The settings (keys) of two ``run.json`` records that differ, outside ``free``."""
    return sorted(k for k in set(a) | set(b) if k not in free and a.get(k) != b.get(k))


def _outcome(t: Trial) -> tuple:
    return (t.success, t.reason, round(t.progress, 6), t.right_object)


def merge_shards(shards: list[tuple[Path, list[Trial], dict[str, Any] | None]]) -> tuple[list[Trial], list[str]]:
    """One trial list from several shards, and warnings. Refuses shards run with other settings or
    weights, and a trial (task, seed, instruction kind) that two shards ran with different outcomes;
    a trial both ran alike is counted once."""
    warnings = []
    runs = [(d, r) for d, _, r in shards if r is not None]
    for d, _, r in shards:
        if r is None:
            warnings.append(f"{d}: no {RUN_FILE}; its settings and weights were not checked")
    if runs:
        ref_dir, ref = runs[0]
        for d, r in runs[1:]:
            diff = run_differences(ref, r)
            if diff:
                raise MergeError(f"{d} was not run like {ref_dir}: "
                                 + "; ".join(f"{k} {r.get(k)!r} vs {ref.get(k)!r}" for k in diff))
    seen: dict[tuple, tuple[Path, Trial]] = {}
    out: list[Trial] = []
    twice: list[str] = []
    for d, trials, _ in shards:
        for t in trials:
            key = trial_key(t)
            if key in seen:
                d0, t0 = seen[key]
                if _outcome(t0) != _outcome(t):
                    raise MergeError(f"{t.task} seed {t.seed} ({t.instruction_kind}) is in {d0} ({t0.reason}, "
                                     f"progress {t0.progress:.3f}) and in {d} ({t.reason}, progress {t.progress:.3f})")
                twice.append(f"{t.task} seed {t.seed}")
                continue
            seen[key] = (d, t)
            out.append(t)
    machines = {json.dumps(r.get("machine"), sort_keys=True) for _, r in runs if r.get("machine") is not None}
    if len(machines) > 1:
        warnings.append("the shards ran on different machines (" + " vs ".join(sorted(machines)) + "): a trial can "
                        "end differently on another CPU type, so compare checkpoints on one machine type")
    if twice:
        warnings.append(f"{len(twice)} trials in more than one shard with the same outcome, counted once: "
                        + ", ".join(twice[:5]) + (" ..." if len(twice) > 5 else ""))
    per_task: dict[str, int] = defaultdict(int)
    for t in out:
        per_task[t.task] += 1
    if len(set(per_task.values())) > 1:
        warnings.append("tasks have unequal trial counts (a shard died part way?): "
                        + ", ".join(f"{k} {v}" for k, v in sorted(per_task.items())))
    out.sort(key=lambda t: (t.task, t.instruction_kind, t.seed))  # one order whatever order the shards came in
    return out, warnings
