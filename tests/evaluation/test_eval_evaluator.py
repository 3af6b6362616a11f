"""The evaluator: reproducible counts on a fixed policy, clear refusals, crashed trials recorded."""

import json

import pytest

from services.evaluation.evaluate import EvalConfig, EvalError, Evaluator, check_checkpoint, check_tasks, right_object
from services.evaluation.report import markdown, summarize, write

pytestmark = pytest.mark.slow


def test_counts_are_reproducible(fixed_checkpoint):
    cfg = EvalConfig(tasks=["press_button"], trials=2, max_time_s=2.0)
    runs = []
    for _ in range(2):
        trials, summary = Evaluator(fixed_checkpoint, cfg).run()
        runs.append([(t.task, t.seed, t.success, round(t.progress, 6), t.reason, t.instruction,
                      round(t.extra["closest_approach_m"], 6)) for t in trials])
        executor = trials[0].extra["executor"]
        assert executor["chunks"] > 0 and executor["idle_ticks"] == 0, "RTC at delay 4: no execution pauses"
    assert runs[0] == runs[1]
    assert summary["tasks"]["press_button"]["trials"] == 2
    # the palm starts away from the named button and never ends up inside the table's extent
    reach = [r[-1] for r in runs[0]]
    assert all(0.0 <= d < 1.0 for d in reach)
    assert summary["tasks"]["press_button"]["closest_approach_m"] == pytest.approx(sum(reach) / 2, abs=1e-6)
    assert "closest reach (cm)" in markdown(summary)


def test_refusals_before_any_trial(fixed_checkpoint, tmp_path):
    with pytest.raises(EvalError, match="valid tasks"):
        check_tasks(["no_such_task"])
    with pytest.raises(EvalError, match="trained for delays up to"):
        Evaluator(fixed_checkpoint, EvalConfig(tasks=["press_button"], latency_steps=7))
    bad = tmp_path / "bad"
    bad.mkdir()
    cfg = json.loads((fixed_checkpoint / "config.json").read_text())
    cfg_s = json.dumps(cfg).replace('"action_dim": 48', '"action_dim": 52')
    (bad / "config.json").write_text(cfg_s)
    if '"action_dim": 52' in cfg_s:
        with pytest.raises(EvalError, match="52-D actions"):
            check_checkpoint(bad, 4)
    with pytest.raises(EvalError, match="not a checkpoint"):
        check_checkpoint(tmp_path / "missing", 4)
    for keep in (4, 33):  # the kept steps must hold the committed prefix and one new step, within the chunk
        with pytest.raises(EvalError, match="execution schedule"):
            Evaluator(fixed_checkpoint, EvalConfig(tasks=["press_button"], keep_steps=keep))


def test_keep_steps_sets_how_many_new_steps_each_chunk_executes(fixed_checkpoint):
    """The paper keeps 12 of 32 steps (8 new per inference); keeping 20 executes 16 new steps of every
    chunk, still without a pause."""
    for keep in (12, 20):
        trials, _ = Evaluator(fixed_checkpoint, EvalConfig(tasks=["press_button"], trials=1, max_time_s=2.0,
                                                           keep_steps=keep)).run()
        ex = trials[0].extra["executor"]
        assert ex["idle_ticks"] == 0 and ex["chunks"] >= 1
        assert ex["chunks"] == -(-ex["executed"] // (keep - 4)), ex  # each chunk ran keep - 4 new steps (the last cut short)


def test_a_crashing_trial_is_recorded_and_evaluation_goes_on(fixed_checkpoint, tmp_path):
    ev = Evaluator(fixed_checkpoint, EvalConfig(tasks=["press_button"], trials=2, max_time_s=1.0))
    calls = {"n": 0}
    real = ev.stack.run_episode

    def flaky(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("simulator exploded")
        return real(*a, **kw)

    ev.stack.run_episode = flaky
    trials, summary = ev.run()
    assert [t.reason for t in trials][0] == "error" and "simulator exploded" in trials[0].error
    assert trials[1].reason in ("timeout", "success", "failure")
    assert summary["tasks"]["press_button"]["errors"] == 1
    js, md = write(tmp_path, trials, summary)
    assert "press_button" in md.read_text() and json.loads(js.read_text())["summary"]["overall"]["trials"] == 2


def test_right_object_scoring():
    p0 = {"roles": {"target": "red_cube"}, "objects": {"red_cube": {"kind": "cube", "color": "red", "pos": [0, 0, 0]},
                                                       "blue_cube": {"kind": "cube", "color": "blue", "pos": [1, 0, 0]},
                                                       "plate": {"kind": "plate", "color": "green", "pos": [2, 0, 0]}}}
    moved_target = {**p0, "objects": {**p0["objects"], "red_cube": {**p0["objects"]["red_cube"], "pos": [0, 0, 0.2]}}}
    assert right_object(p0, moved_target) == (True, [])
    moved_wrong = {**p0, "objects": {**p0["objects"], "blue_cube": {**p0["objects"]["blue_cube"], "pos": [1, 0.1, 0]}}}
    assert right_object(p0, moved_wrong) == (False, ["blue_cube"])
    s = summarize([])
    assert "tasks" in s and markdown(s)


def test_eval_command_logs_each_trial_as_it_finishes(fixed_checkpoint, tmp_path):
    """`egosteer eval` in a log file: one line per trial and trials.jsonl written as they finish."""
    from typer.testing import CliRunner

    from services.cli import _mount_subapps, app

    _mount_subapps()
    out = tmp_path / "ev"
    r = CliRunner().invoke(app, ["eval", "--checkpoint", str(fixed_checkpoint), "--tasks", "press_button",
                                 "--trials", "2", "--max-time-s", "1", "--width", "64", "--height", "64",
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "[1/2] press_button seed 10000:" in r.output and "[2/2] press_button seed 10001:" in r.output
    lines = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    assert [(x["task"], x["seed"]) for x in lines] == [("press_button", 10000), ("press_button", 10001)]
    final = json.loads((out / "results.json").read_text())
    assert [t["reason"] for t in final["trials"]] == [x["reason"] for x in lines]


def test_unseen_paraphrase_trials_are_scored_apart(fixed_checkpoint):
    from services.evaluation.paraphrase import unseen_paraphrase

    ev = Evaluator(fixed_checkpoint, EvalConfig(tasks=["press_button"], trials=1, max_time_s=1.0, paraphrase=unseen_paraphrase))
    told = []
    real = ev.driver.runtime.infer

    def spy(req):
        chunk = real(req)
        told.append(chunk.instruction)
        return chunk

    ev.driver.runtime.infer = spy
    trials, summary = ev.run()
    t = trials[0]
    assert t.reason != "error", t.error
    assert t.instruction_kind == "unseen_paraphrase"
    assert t.instruction not in ev.stack.sim.task.instructions().all()
    assert told and set(told) == {t.instruction}, "every chunk was conditioned on the paraphrase, not the template"
    assert summary["unseen_paraphrases"]["trials"] == 1
    assert "Unseen paraphrases" in markdown(summary)


def test_oracle_point_steers_every_chunk_with_the_true_point(fixed_checkpoint, tmp_path):
    """--oracle-point: each chunk is conditioned on the simulator's own act point (pointer error 0);
    a checkpoint without an act point is refused before any trial."""
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint

    with pytest.raises(EvalError, match="has no act point"):
        Evaluator(fixed_checkpoint, EvalConfig(tasks=["press_button"], oracle_point=True))
    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    cfg.backbone.point_head_dim = 16
    cfg.act_point.enabled = True
    ck = tmp_path / "pointed"
    save_checkpoint(ck, build_model(cfg, seed=0), default_transform(cfg), metadata={"step": 0})
    base = dict(tasks=["press_button"], trials=1, max_time_s=1.5, image_size=(128, 96))
    own, _ = Evaluator(ck, EvalConfig(**base)).run()
    told, summary = Evaluator(ck, EvalConfig(**base, oracle_point=True)).run()
    assert own[0].extra["pointer_error_px"] > 1.0, "an untrained pointer is off"
    # chunks arrive 4 steps after their frame: the button has not moved, so the point is exact
    assert told[0].extra["pointer_error_px"] < 0.5 and told[0].extra["pointer_within_16px"] == 1.0
    assert "act point error (px)" in markdown(summary)
