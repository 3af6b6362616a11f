"""The learning loop in simulation as one recipe (paper section 6, DESIGN.md section 1):

collect scripted demonstrations -> post-train egosteer-tiny -> evaluate -> DAgger round (policy
drives, the scripted operator intervenes, only intervention segments kept) -> refine -> evaluate.

Every stage writes under ``out/`` (shards, runs, results) and the summary compares the two
evaluations on the same seeds, so "did DAgger help" is answered by one command.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from services.evaluation.report import markdown, write


@dataclass
class LoopConfig:
    tasks: list[str]
    demos: int = 50
    trials: int = 20
    dagger_attempts: int = 10
    posttrain_steps: int = 3000
    dagger_steps: int = 1000
    batch_size: int = 16
    image_size: tuple[int, int] = (96, 72)
    eval_seed0: int = 10_000
    dagger_seed0: int = 20_000
    dagger_weight: float = 5.0
    latency_steps: int = 4
    eval_workers: int = 1  # evaluation trials in this many processes (services/evaluation/parallel.py)
    train_overrides: dict[str, Any] = field(default_factory=lambda: dict(TINY_CPU_OVERRIDES))
    dagger_overrides: dict[str, Any] = field(default_factory=lambda: dict(TINY_CPU_DAGGER_OVERRIDES))


def run_loop(cfg: LoopConfig, out: Path | str, say: Callable[[str], None] = print) -> dict[str, Any]:
    from services.evaluation.compare import compare_trials
    from services.evaluation.dagger import dagger_round
    from services.evaluation.evaluate import EvalConfig, check_tasks
    from services.evaluation.parallel import evaluate as run_eval
    from services.teleop.collect import collect
    from services.trainer import recipe_config, train

    check_tasks(cfg.tasks)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    say(f"[loop] 1/6 collecting {cfg.demos} scripted demonstrations per task for {', '.join(cfg.tasks)}")
    demos = collect(cfg.tasks, cfg.demos, out_dir=out / "demos", image_size=cfg.image_size)
    timings["collect_s"] = time.perf_counter() - t0
    say(f"[loop]     {json.dumps(demos.by_task())}")

    t = time.perf_counter()
    say(f"[loop] 2/6 post-training egosteer-tiny for {cfg.posttrain_steps} steps")
    post = train(recipe_config("posttrain", datasets={"demos": demos.shards}, run_dir=str(out / "posttrain"),
                               steps=cfg.posttrain_steps, batch_size=cfg.batch_size, overrides=cfg.train_overrides))
    timings["posttrain_s"] = time.perf_counter() - t

    def evaluate(ck: Path, name: str) -> tuple[list, dict[str, Any]]:
        te = time.perf_counter()
        trials, summary = run_eval(ck, EvalConfig(tasks=cfg.tasks, trials=cfg.trials, seed0=cfg.eval_seed0,
                                                  latency_steps=cfg.latency_steps, image_size=cfg.image_size),
                                   workers=cfg.eval_workers)
        write(out / name, trials, summary, title=f"{name} ({ck})")
        timings[f"{name}_s"] = time.perf_counter() - te
        say(markdown(summary, title=name))
        return trials, summary

    say("[loop] 3/6 evaluating the post-trained policy")
    before_trials, before = evaluate(post.checkpoint, "eval_posttrain")

    t = time.perf_counter()
    say(f"[loop] 4/6 DAgger round: {cfg.dagger_attempts} policy attempts per task with a watching operator")
    dag = dagger_round(post.checkpoint, cfg.tasks, cfg.dagger_attempts, out / "dagger", seed0=cfg.dagger_seed0,
                       latency_steps=cfg.latency_steps, image_size=cfg.image_size)
    timings["dagger_collect_s"] = time.perf_counter() - t
    say(f"[loop]     {dag.interventions} interventions, {dag.segments} segments ({dag.segment_frames} frames), "
        f"handover success {dag.handover_success_rate:.0%}")

    t = time.perf_counter()
    say(f"[loop] 5/6 refining on demonstrations + intervention segments for {cfg.dagger_steps} steps")
    datasets = {"demos": demos.shards, **({"dagger": dag.shards} if dag.shards else {})}
    refined = train(recipe_config("dagger", datasets=datasets, checkpoint=str(post.checkpoint), run_dir=str(out / "dagger_train"),
                                  steps=cfg.dagger_steps, batch_size=cfg.batch_size, weights={"dagger": cfg.dagger_weight},
                                  overrides=cfg.dagger_overrides))
    timings["dagger_train_s"] = time.perf_counter() - t

    say("[loop] 6/6 evaluating the refined policy on the same seeds")
    after_trials, after = evaluate(refined.checkpoint, "eval_dagger")
    paired = compare_trials(before_trials, after_trials)["overall"]  # the same seeds: which trials changed
    timings["total_s"] = time.perf_counter() - t0
    result = {
        "config": asdict(cfg), "timings": timings, "demos": demos.by_task(),
        "dagger": {k: v for k, v in asdict(dag).items() if k != "shards"} | {"handover_success_rate": dag.handover_success_rate},
        "posttrain_checkpoint": str(post.checkpoint), "dagger_checkpoint": str(refined.checkpoint),
        "success_before": before["average_task_success"], "success_after": after["average_task_success"],
        "gain_points": 100 * (after["average_task_success"] - before["average_task_success"]),
        "paired": {"only_before": paired["only_a"], "only_after": paired["only_b"], "p": paired["p"]},
    }
    (out / "loop.json").write_text(json.dumps(result, indent=1, default=str))
    say(f"[loop] average success {before['average_task_success']:.0%} -> {after['average_task_success']:.0%} "
        f"({result['gain_points']:+.0f} points; trials only one solved {paired['only_a']} : {paired['only_b']}, "
        f"sign test p = {paired['p']:.3f}); total {timings['total_s'] / 60:.1f} min; {out / 'loop.json'}")
    return result


#: egosteer-tiny on this CPU (the schedule of services/trainer/recipes/posttrain-tiny.yaml rather than the
#: paper's 2B post-training rates and 2000-step warm-up), world model off (below), one compute
#: thread and one loader process: on 2 shared cores a second intra-op thread loses more to
#: contention than it gains. The rates decay on a cosine to 0.1x: at a constant rate the open-loop
#: error plateaued (30.9 mm at 2000 steps, the same as at 1000, holding still 28.0), while 300 steps
#: at 0.1x the rate brought it to 27.6 mm and widened the gap to shuffled images (30.9 mm).
TINY_CPU_OVERRIDES: dict[str, Any] = {
    "optim.lr": {"backbone": 1e-4, "action_expert": 3e-4, "world_model": 3e-4},
    "optim.warmup_steps": 50, "optim.backbone_warmup_steps": 50, "optim.decay": "cosine",
    "model.overrides": {"world_model": {"enabled": False},
                        "action_expert": {"hidden_size": 128, "intermediate_size": 256, "num_heads": 4}},
    "data.buffer_size": 256, "data.window": 16, "data.num_workers": 1, "data.streams": 2,
    "parallel.cpu_threads": 1,
}

#: Refinement: half the post-training rates, a short warm-up (services/trainer/recipes/dagger-tiny.yaml).
TINY_CPU_DAGGER_OVERRIDES: dict[str, Any] = {
    **{k: v for k, v in TINY_CPU_OVERRIDES.items() if k != "model.overrides"},
    "optim.lr": {"backbone": 5e-5, "action_expert": 1.5e-4, "world_model": 1.5e-4},
    "optim.warmup_steps": 20, "optim.backbone_warmup_steps": 20,
}

#: The first recipe of the stack's checkpoint (2026-12-14): one post-training stage on
#: services/trainer/recipes/posttrain-tiny.yaml. The world model is off: its targets come from a DINOv3
#: teacher, and offline there is only a randomly initialised tiny one whose features teach nothing; its
#: share of the step goes to a wider action expert (128 wide instead of 64: the 64-wide expert's chunks
#: stayed rough, see models/README.md). 0/18 in a spot check; kept to rebuild the old weights.
SIM_RECIPE_V1: dict[str, Any] = {
    "name": "egosteer-tiny-sim v1",
    "tasks": ["pick_up_object", "press_button", "lift_box", "open_drawer", "handover", "stack_cubes"],
    "demos": 50,
    "image_size": (96, 72),
    "stages": [{
        "name": "posttrain", "recipe": "posttrain", "config": "services/trainer/recipes/posttrain-tiny.yaml",
        "set": {
            "optim.steps": 3000, "optim.batch_size": 16, "checkpoint.every": 500,
            "parallel.cpu_threads": 1, "data.num_workers": 1,
            "model.overrides": {"world_model": {"enabled": False},
                                "action_expert": {"hidden_size": 128, "intermediate_size": 256, "num_heads": 4}},
        },
    }],
}

_SIM_YAML = "services/trainer/recipes/posttrain-tiny-sim.yaml"
def _LR(x: float) -> dict[str, float]:
    """One learning rate for every parameter group (the backbone is trained from scratch here)."""
    return {"backbone": x, "action_expert": x, "world_model": x}

#: The recipe of the weights the stack serves now (models/egosteer-tiny-sim, 2026-12-17): the
#: sessions-6/7/8 chain of benchmarks/README.md as one build. 100 scripted demonstrations per task at
#: 128x96 -> post-train 6000 steps (posttrain-tiny-sim.yaml) -> 7000 more from those weights on a fresh
#: cosine from 2e-4 -> one DAgger round (16 attempts per task, the operator takes over after 3 s
#: without progress and finishes) -> 3000 refinement steps on demonstrations + intervention segments
#: (weight 3). About 5 h on one core of this CPU; the committed weights make the stack start at once.
SIM_RECIPE_V2: dict[str, Any] = {
    "name": "egosteer-tiny-sim v2",
    "tasks": ["pick_up_object", "ball_in_bucket", "press_button", "open_drawer", "close_laptop", "lift_box"],
    "demos": 100,
    "image_size": (128, 96),
    "stages": [
        {"name": "posttrain", "recipe": "posttrain", "config": _SIM_YAML, "set": {"optim.steps": 6000}},
        {"name": "continue", "recipe": "posttrain", "config": _SIM_YAML,
         "set": {"optim.steps": 7000, "optim.lr": _LR(2e-4), "optim.warmup_steps": 200,
                 "optim.backbone_warmup_steps": 200, "data.norm_stats": "checkpoint"}},
        {"name": "dagger", "recipe": "dagger", "config": _SIM_YAML,
         "dagger_round": {"attempts": 16, "seed0": 20_000, "stall_s": 3.0, "noise_scale": 0.0, "weight": 3.0},
         "set": {"optim.steps": 3000, "optim.lr": _LR(1e-4), "optim.warmup_steps": 100,
                 "optim.backbone_warmup_steps": 100, "data.norm_stats": "checkpoint", "checkpoint.every": 500}},
    ],
    # written into the installed config.json: every measurement of these weights sampled chunks
    # from eps = 0 (benchmarks/README.md, session 7: smoother chunks), so the stack serves them so too
    "serve_noise_scale": 0.0,
}

_ACT_POINT = {"enabled": True, "reach": True, "reach_direction": True, "reach_fraction": True, "reach_site": "fingertips"}
_ACT_POINT_STAGE_SET = {"optim.lr": _LR(2e-4), "optim.warmup_steps": 100, "optim.backbone_warmup_steps": 100,
                        "data.norm_stats": "checkpoint", "parallel.cpu_threads": 2,
                        "model.overrides.backbone.point_head_dim": 64, "model.overrides.act_point": _ACT_POINT}

#: The weights the stack serves now (2026-12-21, benchmarks/README.md "Session 23"): V2 plus two
#: stages on the stage's own 60 clean and 40 disturbed (DART, 1.5 cm) demonstrations per task.
#: ``act_point``: the pointer, its depth head and the reach (services/policy/README.md) trained onto
#: V2's weights, 3000 steps. ``history``: 2000 more steps with the two history frames 0.1 s apart
#: instead of 1 s (``inputs.history_fps`` 10). Why: with a 1 s history the hand closed on the
#: demonstrations' schedule, above the ball; with 0.1 s it descends (chunk_probe) and the 120 trials
#: went 26 -> 30/120. By hand in that session: ``egosteer train dagger -c posttrain-tiny-sim.yaml
#: --checkpoint PREV --shards CLEAN --shards DART --steps N --set ...`` (runs/s23/train.sh), 32.7 + 36.1 min.
SIM_RECIPE_V3: dict[str, Any] = {
    **SIM_RECIPE_V2,
    "name": "egosteer-tiny-sim v3",
    "stages": [
        *SIM_RECIPE_V2["stages"],
        {"name": "act_point", "recipe": "dagger", "config": _SIM_YAML,
         "demos": [{"episodes": 60, "seed0": 0}, {"episodes": 40, "seed0": 1000, "perturb": 0.015}],
         "set": {"optim.steps": 3000, **_ACT_POINT_STAGE_SET}},
        {"name": "history", "recipe": "dagger", "config": _SIM_YAML,
         "demos": [{"episodes": 60, "seed0": 0}, {"episodes": 40, "seed0": 1000, "perturb": 0.015}],
         "set": {"optim.steps": 2000, **_ACT_POINT_STAGE_SET, "model.overrides.inputs.history_fps": 10.0}},
    ],
}

SIM_RECIPE = SIM_RECIPE_V3  # the committed weights; V1 and V2 rebuild the earlier ones


def build_sim_checkpoint(out: Path | str, work_dir: Path | str | None = None, recipe: dict[str, Any] | None = None,
                         demos_glob: str | None = None, say: Callable[[str], None] = print,
                         steps_scale: float = 1.0) -> Path:
    """Collect scripted demonstrations (or use ``demos_glob``), run the recipe's training stages (each
    from the previous stage's weights; a stage with ``dagger_round`` first deploys them with a watching
    operator and adds the intervention segments to its data); the final policy lands in ``out``.
    ``steps_scale`` shortens every stage (tests: the whole chain in minutes)."""
    import glob
    import tempfile

    from services.trainer import train
    from services.trainer.config import load_config

    r = {**SIM_RECIPE, **(recipe or {})}
    out = Path(out)
    work = Path(work_dir) if work_dir is not None else Path(tempfile.mkdtemp(prefix="egosteer-sim-recipe-"))
    if demos_glob:
        shards = sorted(glob.glob(demos_glob))
        if not shards:
            raise FileNotFoundError(f"no shards match {demos_glob}")
        say(f"[recipe] using {len(shards)} demonstration shards from {demos_glob}")
    else:
        from services.teleop.collect import collect

        say(f"[recipe] collecting {r['demos']} scripted demonstrations per task: {', '.join(r['tasks'])}")
        demos = collect(r["tasks"], r["demos"], out_dir=work / "demos", image_size=tuple(r["image_size"]))
        shards = demos.shards
        say(f"[recipe] {json.dumps(demos.by_task())}")
    checkpoint: Path | None = None
    log: list[dict[str, Any]] = []
    for k, st in enumerate(r["stages"], 1):
        stage_shards = list(shards)
        if st.get("demos"):  # the stage's own demonstrations (e.g. clean + disturbed), collected once
            from services.teleop.collect import collect
            from services.teleop.perturb import PerturbConfig

            stage_shards = []
            for spec in st["demos"]:
                tag = f"demos_s{int(spec.get('seed0', 0))}_n{int(spec['episodes'])}_p{float(spec.get('perturb', 0.0)):g}"
                d = work / tag  # one set per spec: stages asking for the same demonstrations share them
                found = sorted(glob.glob(str(d / "*.tar")))
                if not found:
                    sigma = float(spec.get("perturb", 0.0))
                    say(f"[recipe] stage {st['name']}: collecting {spec['episodes']} demonstrations per task from seed "
                        f"{spec.get('seed0', 0)}" + (f", disturbed at {sigma} m" if sigma else ""))
                    res = collect(r["tasks"], int(spec["episodes"]), seed0=int(spec.get("seed0", 0)), out_dir=d,
                                  image_size=tuple(r["image_size"]), perturb=PerturbConfig(sigma_m=sigma) if sigma else None)
                    found = list(res.shards)
                    say(f"[recipe]     {json.dumps(res.by_task())}")
                stage_shards += found
            log.append({"stage": st["name"], "demo_shards": [str(Path(x).relative_to(work)) for x in stage_shards]})
        datasets = [{"name": "robot", "shards": stage_shards, "weight": 1}]
        dr = st.get("dagger_round")
        if dr:
            from services.evaluation.dagger import dagger_round
            from services.teleop.scripted.operator import InterventionPlan

            if checkpoint is None:
                raise ValueError(f"stage {st['name']!r}: a DAgger round needs a trained policy from an earlier stage")
            say(f"[recipe] stage {k}/{len(r['stages'])} {st['name']}: DAgger round, {dr['attempts']} attempts per task")
            plan = InterventionPlan(on_stall=True, stall_s=float(dr["stall_s"]), handback_after=dr.get("handback_after"),
                                    max_interventions=1)
            dag = dagger_round(checkpoint, r["tasks"], int(dr["attempts"]), work / f"{st['name']}_round", seed0=int(dr["seed0"]),
                               plan=plan, image_size=tuple(r["image_size"]), noise_scale=dr.get("noise_scale"))
            say(f"[recipe]     {dag.interventions} interventions -> {dag.segments} segments ({dag.segment_frames} frames)")
            log.append({"stage": st["name"], "dagger_round": {"interventions": dag.interventions, "segments": dag.segments,
                                                              "segment_frames": dag.segment_frames}})
            if dag.shards:
                datasets.append({"name": "dagger", "shards": list(dag.shards), "weight": float(dr.get("weight", 3.0)),
                                 "segments": "intervention"})
        sets = dict(st["set"])
        if steps_scale != 1.0:
            sets["optim.steps"] = max(1, int(round(sets.get("optim.steps", 1000) * steps_scale)))
            for key in ("optim.warmup_steps", "optim.backbone_warmup_steps"):
                sets[key] = max(1, int(round(sets.get(key, 100) * steps_scale)))
            sets["checkpoint.every"] = sets["optim.steps"]  # only the stage's last weights
        overrides = {**sets, "run_dir": str(work / st["name"]), "data.datasets": datasets}
        if checkpoint is not None:
            overrides["init.checkpoint"] = str(checkpoint)
        cfg = load_config(st["config"], recipe=st.get("recipe"), overrides=overrides)
        say(f"[recipe] stage {k}/{len(r['stages'])} {st['name']}: {cfg.recipe} for {cfg.optim.steps} steps in {work / st['name']}")
        res = train(cfg)
        checkpoint = Path(res.checkpoint)
        log.append({"stage": st["name"], "steps": cfg.optim.steps, "checkpoint": str(checkpoint)})
    assert checkpoint is not None, "a recipe has at least one stage"
    recipe_json = json.dumps({**r, "demo_shards": [Path(x).name for x in shards], "built": log}, indent=1, default=list)
    extra = {"recipe.json": recipe_json}
    if r.get("serve_noise_scale") is not None:
        cfg_json = json.loads((checkpoint / "config.json").read_text())
        cfg_json["config"]["flow"]["inference_noise_scale"] = float(r["serve_noise_scale"])
        extra["config.json"] = json.dumps(cfg_json, indent=1)
    return install_checkpoint(checkpoint, out, extra=extra)


def install_checkpoint(src: Path | str, out: Path | str, extra: dict[str, str] | None = None) -> Path:
    """Copy a checkpoint directory to ``out`` atomically (a reader never sees half a checkpoint)."""
    import shutil

    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    for name, text in (extra or {}).items():
        (tmp / name).write_text(text)
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out
