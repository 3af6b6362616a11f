"""The RTC ablation (paper section 6): the same tasks and seeds at the deployment delay, with
training-time RTC on (chunks conditioned on the committed prefix) and off (a checkpoint trained
with d = 0 only, its chunks pasted after the prefix: the seam the paper's RTC removes).

Per variant: success, execution pauses (action steps without a fresh action) and the wrist jerk
at chunk seams against the jerk inside chunks, pooled over all trials (see
:class:`~services.evaluation.evaluate.ExecutionTrace`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from services.evaluation.evaluate import DEPLOY_DELAY, EvalConfig
from services.evaluation.parallel import evaluate
from services.evaluation.report import Trial, write


@dataclass
class Variant:
    name: str
    checkpoint: Path
    prefix_mode: str  # "rtc" | "naive"
    blend_steps: int = 0  # executor seam cross-fade (services/teleop/rtc.py), the same for every arm compared


def run_ablation(variants: list[Variant], tasks: list[str], trials: int, out: Path, *, seed0: int = 10_000,
                 latency_steps: int = DEPLOY_DELAY, image_size: tuple[int, int] = (96, 72),
                 progress: Callable[[str, Trial], None] | None = None, max_time_s: float | None = None,
                 noise_scale: float | None = None, workers: int = 1) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    out.mkdir(parents=True, exist_ok=True)
    for v in variants:
        cfg = EvalConfig(tasks=tasks, trials=trials, seed0=seed0, latency_steps=latency_steps, image_size=image_size,
                         prefix_mode=v.prefix_mode, max_time_s=max_time_s, blend_steps=v.blend_steps,
                         noise_scale=noise_scale)
        res, summary = evaluate(v.checkpoint, cfg, workers,
                                progress=(lambda tr, n=v.name: progress(n, tr)) if progress else None)
        write(out / v.name, res, summary, title=f"{v.name}: {v.checkpoint} ({v.prefix_mode})")
        rows[v.name] = {"checkpoint": str(v.checkpoint), "prefix_mode": v.prefix_mode, "blend_steps": v.blend_steps,
                        "average_task_success": summary["average_task_success"], **(summary["execution"] or {})}
    result = {"tasks": tasks, "trials": trials, "delay": latency_steps, "variants": rows}
    (out / "ablation.json").write_text(json.dumps(result, indent=1))
    (out / "ablation.md").write_text(markdown(result))
    return result


def _f(x: float, fmt: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def markdown(result: dict[str, Any]) -> str:
    lines = [f"### RTC ablation at delay {result['delay']} ({', '.join(result['tasks'])}; {result['trials']} trials per task)", "",
             "| variant | chunk mode | seam blend | success | policy steps | pauses | jerk at seams (m/s^3) | jerk inside chunks "
             "| ratio | jerk, all windows |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in result["variants"].items():
        lines.append(f"| {name} | {r['prefix_mode']} | {r.get('blend_steps', 0)} | {_f(100 * r['average_task_success'], '{:.0f}%')} | "
                     f"{r.get('policy_steps', 0)} | {r.get('pauses', 0)} | {_f(r.get('jerk_boundary'), '{:.1f}')} | "
                     f"{_f(r.get('jerk_inside'), '{:.1f}')} | {_f(r.get('jerk_ratio'), '{:.2f}')} | {_f(r.get('jerk_all'), '{:.1f}')} |")
    return "\n".join(lines) + "\n"
