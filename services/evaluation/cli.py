"""``egosteer eval``: seeded trials per task, results table in markdown and JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from services.policy.protocol import PREFIX_MODES


def eval_command(
    checkpoint: Annotated[Path, typer.Option(help="checkpoint directory")],
    tasks: Annotated[str, typer.Option(help="comma-separated task names (see `egosteer sim tasks`)")],
    trials: Annotated[int, typer.Option(help="trials per task")] = 20,
    seed0: Annotated[int, typer.Option(help="first seed; trial i uses seed0 + i")] = 10_000,
    latency_steps: Annotated[int, typer.Option(help="simulated inference latency in action steps (= RTC delay)")] = 4,
    out: Annotated[Path, typer.Option(help="results directory (results.md, results.json, trials.jsonl as they finish)")] = Path("runs/eval"),
    videos: Annotated[bool, typer.Option(help="write a head-camera video per trial")] = False,
    max_time_s: Annotated[Optional[float], typer.Option(help="cut every trial at this many simulated seconds "
                                                             "(a quick smoke run; default: each task's own limit)")] = None,
    width: Annotated[int, typer.Option(help="render width")] = 160,
    height: Annotated[int, typer.Option(help="render height")] = 120,
    prefix_mode: Annotated[str, typer.Option(help="rtc: chunks conditioned on the committed prefix (training-time RTC); "
                                                  "naive: unconditioned chunks with the prefix pasted (the no-RTC baseline); "
                                                  "guided: unconditioned chunks guided toward the prefix and the previous plan "
                                                  "(inference-time RTC), the prefix pasted")] = "rtc",
    condition_steps: Annotated[Optional[int], typer.Option(help="with --prefix-mode rtc: condition each chunk on at most the "
                                                               "first N committed steps and paste the rest (default: all)")] = None,
    keep_steps: Annotated[int, typer.Option(help="steps of each 32-step chunk the executor keeps: the committed prefix plus the "
                                                 "new steps it executes (the paper: 12, i.e. 8 new steps per inference)")] = 12,
    noise_scale: Annotated[Optional[float], typer.Option(help="initial-noise scale in [0, 1] (0: deterministic chunks; "
                                                              "default: the checkpoint's)")] = None,
    blend_steps: Annotated[int, typer.Option(help="cross-fade the first N new steps of each chunk from the previous plan "
                                                  "(0: switch at the seam; see services/teleop/rtc.py)")] = 0,
    unseen_paraphrases: Annotated[bool, typer.Option(help="instruct every trial with a rewrite of its instruction that no "
                                                          "training template uses (services/evaluation/paraphrase.py)")] = False,
    oracle_point: Annotated[bool, typer.Option(help="steer every chunk with the simulator's true act point instead of "
                                                    "the policy's own (act_point checkpoints): success when its pointer is right")] = False,
    live: Annotated[bool, typer.Option(help="run the trials through a running stack (egosteer up, docker compose up) with "
                                            "asynchronous inference over the bus; its policy server must serve --checkpoint. "
                                            "Latency, resolution, prefix mode, noise and blending are then the stack's own")] = False,
    connect: Annotated[Optional[str], typer.Option("--connect", help="with --live: the stack's router endpoint "
                                                                     "(default: EGOSTEER_ZENOH_CONNECT or tcp/127.0.0.1:7447)")] = None,
    robot_id: Annotated[Optional[str], typer.Option("--robot-id", help="with --live: the robot's topic namespace")] = None,
    workers: Annotated[int, typer.Option(help="in-process trials in this many worker processes (one core each; 0: one per "
                                              "core); the results do not depend on it")] = 1,
) -> None:
    """Evaluate a checkpoint in simulation: in one process, faster than real time, or with ``--live``
    through the running stack.

    Each finished trial is appended to ``OUT/trials.jsonl`` at once (a long evaluation that dies keeps
    what it measured) and, when the output is not a terminal (a log file, a cluster job), printed as
    one line, where an interactive run shows a progress bar."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from services.evaluation.evaluate import EvalConfig, EvalError, Evaluator, check_checkpoint, check_tasks
    from services.evaluation.parallel import evaluate
    from services.evaluation.paraphrase import unseen_paraphrase
    from services.evaluation.report import markdown, trial_line, write

    names = [t.strip() for t in tasks.split(",") if t.strip()]
    if prefix_mode not in PREFIX_MODES:
        typer.echo(f"error: --prefix-mode must be one of {', '.join(PREFIX_MODES)}, got {prefix_mode!r}", err=True)
        raise typer.Exit(2)
    if condition_steps is not None and (condition_steps < 0 or prefix_mode != "rtc"):
        typer.echo("error: --condition-steps needs --prefix-mode rtc and N >= 0", err=True)
        raise typer.Exit(2)
    workers = _workers(workers)
    console = Console()
    node = None
    ev = None
    if live:
        if workers > 1:
            typer.echo("error: --workers is an in-process option (a live evaluation runs the stack's own robot)", err=True)
            raise typer.Exit(2)
        if videos or unseen_paraphrases or oracle_point:
            typer.echo("error: --videos, --unseen-paraphrases and --oracle-point are in-process options (record the live stack with "
                       "`egosteer monitor --rerun FILE.rrd`)", err=True)
            raise typer.Exit(2)
        try:
            node, ev, served_id = _live_evaluator(checkpoint, names, trials, seed0, max_time_s, connect, robot_id)
        except (EvalError, ValueError, KeyError) as e:
            console.print(f"[red]error:[/] {e}")
            raise typer.Exit(2)
        console.print(f"live: {len(names) * trials} trials through the stack's policy server "
                      f"({served_id})", highlight=False)
    else:
        cfg = EvalConfig(tasks=names, trials=trials, seed0=seed0, latency_steps=latency_steps, image_size=(width, height),
                         video_dir=out / "videos" if videos else None, prefix_mode=prefix_mode,
                         condition_steps=condition_steps, keep_steps=keep_steps,
                         noise_scale=noise_scale, max_time_s=max_time_s, blend_steps=blend_steps,
                         paraphrase=unseen_paraphrase if unseen_paraphrases else None, oracle_point=oracle_point)
        try:
            if workers > 1:  # the workers build their own evaluators; refuse here what can be refused cheaply
                check_tasks(cfg.tasks)
                check_checkpoint(checkpoint, cfg.latency_steps, cfg.prefix_mode)
            else:
                ev = Evaluator(checkpoint, cfg)
        except EvalError as e:
            console.print(f"[red]error:[/] {e}")
            raise typer.Exit(2)
    out.mkdir(parents=True, exist_ok=True)
    _write_run(out, checkpoint, live=live, tasks=names, trials=trials, seed0=seed0, max_time_s=max_time_s,
               **({"served_id": served_id} if live else
                  {"latency_steps": latency_steps, "image_size": [width, height], "prefix_mode": prefix_mode,
                   "condition_steps": condition_steps, "keep_steps": keep_steps,
                   "noise_scale": noise_scale, "blend_steps": blend_steps, "unseen_paraphrases": unseen_paraphrases,
                   "oracle_point": oracle_point, "workers": workers}))
    log = out / "trials.jsonl"
    log.write_text("")
    total = len(names) * trials
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, disable=not console.is_terminal) as bar:
        job = bar.add_task("trials", total=total)
        done = {"n": 0, "ok": 0}

        def tick(tr) -> None:
            done["n"] += 1
            done["ok"] += tr.success
            with log.open("a") as f:
                f.write(trial_line(tr))
            line = f"{tr.task} seed {tr.seed}: {tr.reason} ({done['ok']} ok)"
            bar.update(job, advance=1, description=line)
            if not console.is_terminal:
                console.print(f"[{done['n']}/{total}] {line} in {tr.wall_s:.1f} s wall", highlight=False)

        try:
            if ev is not None:
                results, summary = ev.run(progress=tick)
            else:
                results, summary = evaluate(checkpoint, cfg, workers, progress=tick)
        except EvalError as e:
            console.print(f"[red]error:[/] {e}")
            raise typer.Exit(2)
        finally:
            if node is not None:
                node.close()
    title = f"Evaluation of {checkpoint}" + (" (live stack)" if live else "")
    js, md = write(out, results, summary, title=title)
    console.print(markdown(summary, title=title))
    console.print(f"wrote {md} and {js}")


def _workers(n: int) -> int:
    """``--workers`` resolved (0: one per core), or exit 2 with the reason."""
    from services.evaluation.parallel import resolve_workers

    try:
        return resolve_workers(n)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)


def _write_run(out: Path, checkpoint: Path, **settings) -> None:
    """``OUT/run.json``: what this evaluation ran, so that ``egosteer eval-merge`` can refuse shards
    that are not slices of one evaluation (other weights, delay, resolution, noise or blending)."""
    from services.evaluation.report import machine_info, write_run
    from services.policy.runtime import checkpoint_id, weights_digest

    write_run(out, {"checkpoint": str(checkpoint), "checkpoint_id": checkpoint_id(checkpoint).partition("@")[2],
                    "weights_sha256": weights_digest(checkpoint), **settings,
                    **({} if settings.get("live") else {"machine": machine_info()})})  # live: the stack's machine ran it


def eval_merge_command(
    shards: Annotated[list[Path], typer.Argument(help="`egosteer eval --out` directories, each a slice of the "
                                                      "tasks or seeds of one evaluation")],
    out: Annotated[Path, typer.Option(help="where the merged results.md, results.json and trials.jsonl go")] = Path("runs/eval"),
) -> None:
    """Merge the shards of one evaluation run in several processes or on several machines (split by
    ``--tasks`` or ``--seed0``) into one results table, as if one process had run every trial.

    Refused (exit 2) when the shards ran other weights or settings (their ``run.json``), or when two
    shards hold the same trial with different outcomes; shards that died part way count the trials
    they finished."""
    from rich.console import Console

    from services.evaluation.report import (MergeError, markdown, merge_shards, read_shard, summarize, trial_line,
                                            write, write_run)

    console = Console(soft_wrap=True)  # messages and the table stay one line each in logs
    try:
        loaded = [(d, *read_shard(d)) for d in shards]
        trials, warnings = merge_shards(loaded)
    except MergeError as e:
        console.print(f"[red]error:[/] {e}")
        raise typer.Exit(2)
    for w in warnings:
        console.print(f"[yellow]warning:[/] {w}", highlight=False)
    if not trials:
        console.print("[red]error:[/] the shards hold no trials")
        raise typer.Exit(2)
    runs = [r for _, _, r in loaded if r is not None]
    ckpts = sorted({r.get("checkpoint", "?") for r in runs})
    title = f"Evaluation of {', '.join(ckpts) if ckpts else 'unknown checkpoint'} ({len(shards)} shards merged)"
    summary = summarize(trials)
    js, md = write(out, trials, summary, title=title)
    (out / "trials.jsonl").write_text("".join(trial_line(t) for t in trials))
    if runs:
        write_run(out, {**runs[0], "tasks": sorted({t.task for t in trials}), "trials": None, "seed0": None,
                        "shards": [str(d) for d in shards]})
    console.print(markdown(summary, title=title))
    console.print(f"wrote {md} and {js}")


def eval_compare_command(
    a: Annotated[Path, typer.Argument(help="the baseline: an `egosteer eval --out` or `eval-merge --out` directory")],
    b: Annotated[list[Path], typer.Argument(help="the candidate(s), run on the same seeds")],
    out: Annotated[Optional[Path], typer.Option(help="write compare.md and compare.json here")] = None,
) -> None:
    """Compare evaluations trial by trial on the seeds they all ran. With one candidate: each run's
    successes per task, the trials only one solved and the sign test on that split (is B's gain more
    than the seeds' luck?). With several: one table, a row per run, each against the baseline.

    Refused (exit 2) when the runs share no trial; a warning names each run setting (delay, resolution,
    noise, blending) a candidate did not share with the baseline."""
    import json

    from rich.console import Console

    from services.evaluation.compare import compare_dirs, compare_many_dirs, compare_many_markdown, compare_markdown
    from services.evaluation.report import MergeError

    console = Console(soft_wrap=True)
    try:
        if len(b) == 1:
            result, differences = compare_dirs(a, b[0])
        else:
            result, differences = compare_many_dirs([a, *b])
    except MergeError as e:
        console.print(f"[red]error:[/] {e}")
        raise typer.Exit(2)
    for d in differences:
        console.print(f"[yellow]warning:[/] {'the runs differ in ' if len(b) == 1 else ''}{d}", highlight=False)
    result["settings_differences"] = differences
    md = compare_markdown(result) if len(b) == 1 else compare_many_markdown(result)
    console.print(md, highlight=False)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "compare.md").write_text(md)
        (out / "compare.json").write_text(json.dumps(result, indent=1) + "\n")
        console.print(f"wrote {out / 'compare.md'} and {out / 'compare.json'}")


def eval_pointing_command(
    checkpoint: Annotated[Path, typer.Option(help="checkpoint directory")],
    data: Annotated[Path, typer.Option(help="a held-out `egosteer sim grounding` export (seeds the training export "
                                            "never used)")],
    limit: Annotated[Optional[int], typer.Option(help="score at most this many records")] = None,
    out: Annotated[Optional[Path], typer.Option(help="write the summary JSON here")] = None,
    head: Annotated[bool, typer.Option(help="score the pointer head's choice of image token (its centre) "
                                            "instead of the decoded answer (checkpoints trained with one)")] = False,
) -> None:
    """Does the backbone point at what the instruction names? Greedy answers to each record's first question,
    scored in [0, 1000] image units against a constant point per task (it knows the task, not the scene)."""
    import json

    from rich.console import Console
    from rich.progress import Progress

    from services.evaluation.pointing import evaluate_pointing

    console = Console(soft_wrap=True)
    try:
        with Progress(transient=True, console=console) as bar:
            job = bar.add_task("records", total=limit)
            res = evaluate_pointing(checkpoint, data, limit, progress=lambda _r: bar.advance(job, 1), head=head)
    except (ValueError, FileNotFoundError) as e:
        console.print(f"[red]error:[/] {e}")
        raise typer.Exit(2)
    r = res["hit_radius"]
    console.print(f"| task | records | parsed | mean error | hits (<= {r:.0f}) | constant point: error, hits |")
    console.print("|---|---|---|---|---|---|")
    if head:
        console.print("(pointer head: the centre of the token it picks; 'parsed' counts picks of the true token, "
                      "and the constant point's token is the third baseline number)")
    for name, b in [*res["per_task"].items(), ("all", res["all"])]:
        err = f"{b['mean_error']:.0f}" if b["mean_error"] is not None else "-"
        base = f"{b['baseline_mean_error']:.0f}, {b['baseline_hits']}"
        if head:
            b = {**b, "parsed": b.get("same_token", 0)}
            base += f", {b.get('baseline_same_token', 0)}"
        console.print(f"| {name} | {b['n']} | {b['parsed']} | {err} | {b['hits']} | {base} |")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=1))
        console.print(f"wrote {out}")


def _live_evaluator(checkpoint: Path, tasks: list[str], trials: int, seed0: int, max_time_s: float | None,
                    connect: str | None, robot_id: str | None):
    """(node, :class:`~services.evaluation.live.LiveEvaluator`, served model id) for the stack at
    ``connect``, after checking that its policy server serves ``checkpoint`` (same config and norm
    stats: :func:`checkpoint_id`)."""
    from services.evaluation.evaluate import EvalError, check_tasks
    from services.evaluation.live import LiveConfig, LiveEvaluator
    from services.policy.runtime import checkpoint_id
    from shared.bus.config import BusConfig
    from shared.bus.node import Node

    check_tasks(tasks)
    if not (checkpoint / "config.json").is_file():
        raise EvalError(f"{checkpoint}: not a checkpoint directory (no config.json)")
    node = Node("eval-live", BusConfig.from_env(connect=connect, robot_id=robot_id))
    try:
        try:
            served = node.rpc(node.topics.rpc("policy"), "status", timeout=10.0).result
        except (TimeoutError, RuntimeError) as e:
            raise EvalError(f"no policy server answered on {node.config.connect or 'the bus'} "
                            f"(robot {node.topics.prefix}): is the stack up? ({e})") from e
        served_id = str((served or {}).get("details", {}).get("model_id", ""))
        want = checkpoint_id(checkpoint)
        if served_id.partition("@")[2] != want.partition("@")[2]:
            raise EvalError(f"the stack's policy server serves {served_id or 'an unknown checkpoint'}, not {checkpoint} "
                            f"({want}): start it with --set checkpoint={checkpoint}")
        ev = LiveEvaluator(node, LiveConfig(tasks=tasks, trials=trials, seed0=seed0, max_time_s=max_time_s))
        return node, ev, served_id
    except BaseException:
        node.close()
        raise


def loop_command(
    tasks: Annotated[str, typer.Option(help="comma-separated task names")],
    out: Annotated[Path, typer.Option(help="output directory (demos, runs, results, loop.json)")] = Path("runs/loop"),
    demos: Annotated[int, typer.Option(help="scripted demonstrations per task")] = 50,
    trials: Annotated[int, typer.Option(help="evaluation trials per task")] = 20,
    dagger_attempts: Annotated[int, typer.Option(help="policy attempts per task in the DAgger round")] = 10,
    posttrain_steps: Annotated[int, typer.Option(help="post-training optimizer steps")] = 3000,
    dagger_steps: Annotated[int, typer.Option(help="refinement optimizer steps")] = 1000,
    batch_size: Annotated[int, typer.Option()] = 16,
    workers: Annotated[int, typer.Option(help="evaluation trials in this many worker processes (0: one per core)")] = 1,
) -> None:
    """collect -> post-train -> evaluate -> DAgger round -> refine -> evaluate, in one command."""
    from services.evaluation.evaluate import EvalError
    from services.evaluation.loop import LoopConfig, run_loop

    names = [t.strip() for t in tasks.split(",") if t.strip()]
    workers = _workers(workers)
    try:
        run_loop(LoopConfig(tasks=names, demos=demos, trials=trials, dagger_attempts=dagger_attempts,
                            posttrain_steps=posttrain_steps, dagger_steps=dagger_steps, batch_size=batch_size,
                            eval_workers=workers), out)
    except EvalError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)


def ablate_rtc_command(
    rtc_checkpoint: Annotated[Path, typer.Option(help="checkpoint post-trained with training-time RTC (d ~ U{0..5})")],
    no_rtc_checkpoint: Annotated[Path, typer.Option(help="the same recipe trained with d = 0 only")],
    tasks: Annotated[str, typer.Option(help="comma-separated task names")],
    trials: Annotated[int, typer.Option(help="trials per task")] = 20,
    seed0: Annotated[int, typer.Option(help="first seed")] = 10_000,
    latency_steps: Annotated[int, typer.Option(help="deployment delay in action steps")] = 4,
    out: Annotated[Path, typer.Option(help="results directory")] = Path("runs/ablate-rtc"),
    width: Annotated[int, typer.Option()] = 96,
    height: Annotated[int, typer.Option()] = 72,
    blend_steps: Annotated[list[int], typer.Option(help="executor seam cross-fade; repeat (--blend-steps 0 --blend-steps 8) "
                                                        "to run every arm at each")] = [0],  # noqa: B006 - typer needs a literal
    noise_scale: Annotated[Optional[float], typer.Option(help="initial-noise scale in [0, 1] (default: the checkpoint's)")] = None,
    workers: Annotated[int, typer.Option(help="evaluation trials in this many worker processes (0: one per core)")] = 1,
) -> None:
    """RTC on vs off at the deployment delay: success, execution pauses, chunk-seam vs inside-chunk jerk."""
    from rich.console import Console

    from services.evaluation.ablation import Variant, markdown, run_ablation
    from services.evaluation.evaluate import EvalError

    names = [t.strip() for t in tasks.split(",") if t.strip()]
    workers = _workers(workers)
    console = Console()
    variants = [Variant(f"{name}{f'-blend{b}' if b else ''}", ck, mode, b) for b in blend_steps
                for name, ck, mode in (("rtc", rtc_checkpoint, "rtc"), ("no-rtc", no_rtc_checkpoint, "naive"))]
    try:
        res = run_ablation(variants, names, trials, out, seed0=seed0, latency_steps=latency_steps, image_size=(width, height),
                           progress=lambda v, tr: console.print(f"{v}: {tr.task} seed {tr.seed}: {tr.reason}"),
                           noise_scale=noise_scale, workers=workers)
    except EvalError as e:
        console.print(f"[red]error:[/] {e}")
        raise typer.Exit(2)
    console.print(markdown(res))
    console.print(f"wrote {out / 'ablation.md'} and {out / 'ablation.json'}")


def dagger_round_command(
    checkpoint: Annotated[Path, typer.Option(help="the policy to deploy (a post-trained checkpoint directory)")],
    tasks: Annotated[str, typer.Option(help="comma-separated task names")],
    attempts: Annotated[int, typer.Option(help="policy attempts per task")] = 10,
    seed0: Annotated[int, typer.Option(help="first seed (DAgger seeds stay clear of evaluation seeds 10000..)")] = 20_000,
    out: Annotated[Path, typer.Option(help="where the intervention shards and summary.json go")] = Path("runs/dagger"),
    stall_s: Annotated[float, typer.Option(help="the operator takes over after this long without task progress")] = 3.0,
    handback_after: Annotated[Optional[float], typer.Option(help="seconds of correction before handing back "
                                                                "(default: correct until the task is done)")] = None,
    max_interventions: Annotated[int, typer.Option(help="interventions per attempt at most")] = 1,
    latency_steps: Annotated[int, typer.Option(help="simulated inference latency in action steps (= RTC delay)")] = 4,
    width: Annotated[int, typer.Option(help="render width (the checkpoint's training resolution)")] = 160,
    height: Annotated[int, typer.Option(help="render height")] = 120,
    noise_scale: Annotated[Optional[float], typer.Option(help="initial-noise scale in [0, 1] (default: the checkpoint's)")] = None,
    approach: Annotated[str, typer.Option(help="the operator's way onto grasps and presses when correcting: hover or "
                                               "sweep (use the demonstrations')")] = "hover",
    keep_failed_segments: Annotated[bool, typer.Option(help="also write corrections that ran to the end of an "
                                                           "attempt that still failed")] = False,
    workers: Annotated[int, typer.Option(help="attempts in this many worker processes, each on a range of the seeds "
                                              "(0: one per core)")] = 1,
) -> None:
    """One DAgger collection round: the policy drives, the scripted operator watches and takes over when
    the attempt stalls, corrects, and hands back; only the intervention segments are written (not the
    corrections that ran to the end of a failed attempt, unless --keep-failed-segments).

    Refine on them with ``egosteer train dagger --shards robot=DEMOS --shards dagger=OUT/*.tar
    --segments dagger=intervention``, weighting the two so that a segment frame is drawn about as
    often as a demonstration frame (each dataset's share is weight x sqrt(frames)). Few segments
    weighted up (``--weight dagger=3``, or ``--set data.balance=task``, which gives 4 segments a
    fifth of their task) cost the tasks that worked (benchmarks/README.md, sessions 8-24);
    ``--set data.balance=base`` keeps every task's share of the demonstrations, but in a short
    refinement any change of the mix cost the tasks that worked (session 30)."""
    import json
    import time
    from dataclasses import asdict

    from services.evaluation.dagger import dagger_round
    from services.evaluation.evaluate import EvalError
    from services.teleop.scripted.operator import InterventionPlan

    names = [t.strip() for t in tasks.split(",") if t.strip()]
    workers = _workers(workers)
    plan = InterventionPlan(on_stall=True, stall_s=stall_s, handback_after=handback_after, max_interventions=max_interventions)
    total = len(names) * attempts
    state = {"n": 0, "t0": time.perf_counter()}

    def said(res) -> None:
        state["n"] += 1
        el = time.perf_counter() - state["t0"]
        typer.echo(f"[{state['n']}/{total}] {res.task} seed {res.seed}: {res.reason}, {len(res.interventions)} intervention(s) "
                   f"({el / 60:.1f} min, ~{el / state['n'] * (total - state['n']) / 60:.0f} min left)")

    try:
        s = dagger_round(checkpoint, names, attempts, out, seed0=seed0, plan=plan, latency_steps=latency_steps,
                         image_size=(width, height), noise_scale=noise_scale, on_attempt=said, approach=approach,
                         keep_failed=keep_failed_segments, workers=workers)
    except (EvalError, ValueError, RuntimeError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    summary = {**asdict(s), "handover_success_rate": s.handover_success_rate, "plan": asdict(plan),
               "checkpoint": str(checkpoint), "wall_s": time.perf_counter() - state["t0"],
               "workers": workers}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    typer.echo(f"{s.attempts} attempts, {s.successes} successes, {s.interventions} interventions -> {s.segments} segments "
               f"({s.segment_frames} frames; {s.policy_frames} policy-driven frames and {s.failed_segments} failed "
               f"corrections not written); handover success "
               f"{s.handover_success_rate:.0%}; wrote {', '.join(s.shards) or 'no shards'} and {out / 'summary.json'}")
