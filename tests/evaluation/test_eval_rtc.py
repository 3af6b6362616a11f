"""The RTC ablation's measures on the real control path: pauses and chunk-seam jerk.

A chunk source whose chunks continue one smooth path (what a prefix-conditioned policy does) must
show boundary jerk close to inside jerk; one whose chunks jump after the committed prefix (the
seam of an unconditioned policy) must show it far above. Both run through the arbiter's RTC
executor, the controller and the simulator with the deployment delay of 4 steps.
"""

import numpy as np
import pytest

from services.evaluation.evaluate import ExecutionTrace
from services.evaluation.report import Trial, execution
from services.teleop.policy_drivers import FunctionPolicy
from services.teleop.stack import RobotStack

pytestmark = pytest.mark.slow


def _path_source(seam_jump: float):
    """Absolute chunks along one slow sinusoid of both wrists; ``seam_jump`` offsets every other chunk."""
    base: dict[str, np.ndarray] = {}
    n = {"chunks": 0}

    def fn(step: int, state: np.ndarray, prefix: np.ndarray) -> np.ndarray:
        if "s" not in base:
            base["s"] = np.asarray(state, dtype=np.float64).copy()
        k = step + np.arange(32)
        chunk = np.repeat(base["s"][None], 32, axis=0)
        off = 0.03 * np.sin(2 * np.pi * k / 90.0)
        for o in (0, 24):
            chunk[:, o + 2] += off  # wrist z in the camera frame
        n["chunks"] += 1
        chunk[len(prefix):, [2, 26]] += seam_jump * (n["chunks"] % 2)
        chunk[: len(prefix)] = prefix
        return chunk

    return fn


def _run(seam_jump: float, blend: int = 0) -> dict:
    from services.teleop.arbiter import ArbiterConfig
    from services.teleop.rtc import RtcSchedule

    stack = RobotStack(image_size=None, policy=FunctionPolicy(_path_source(seam_jump), latency_steps=4),
                       arbiter=ArbiterConfig(schedule=RtcSchedule(blend=blend)))
    trace = ExecutionTrace()
    stack.run_episode("press_button", 0, driver="policy", max_time=4.0, stop_on_success=False,
                      on_tick=lambda st, out: trace.on_tick(st.arbiter, out))
    tr = Trial(task="press_button", category="x", seed=0, success=False, progress=0.0, time_to_success_s=None,
               reason="timeout", extra={"execution": trace.summary()})
    return execution([tr])


def test_continuous_chunks_have_no_seam_jerk_and_no_pauses():
    ex = _run(0.0)
    assert ex["policy_steps"] > 100
    assert ex["pauses"] == 0
    assert ex["jerk_ratio"] < 1.5, ex


def test_jumping_chunks_show_seam_jerk():
    ex = _run(0.01)
    assert ex["pauses"] == 0
    assert ex["jerk_ratio"] > 3.0, ex


def test_seam_blending_removes_most_of_the_seam_jerk_on_the_control_path():
    raw, blended = _run(0.01), _run(0.01, blend=12)
    assert blended["pauses"] == 0
    assert blended["jerk_boundary"] < 0.2 * raw["jerk_boundary"], (raw, blended)
    assert blended["jerk_all"] < 0.5 * raw["jerk_all"], "not moved into the chunk: removed"


def test_ablation_runs_both_variants_on_the_same_seeds(tmp_path):
    """RTC on (a d ~ U{0..5} checkpoint, conditioned chunks) vs off (a d = 0 checkpoint, naive seam)."""
    import json

    from services.evaluation.ablation import Variant, run_ablation
    from services.evaluation.evaluate import EvalError
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint

    cks = {}
    for name, d in (("rtc", 5), ("no_rtc", 0)):
        cfg = get_config("egosteer-tiny")
        cfg.flow.train_max_delay = d
        cks[name] = save_checkpoint(tmp_path / name, build_model(cfg, seed=0), default_transform(cfg), metadata={"step": 0})
    with pytest.raises(EvalError, match="trained for delays up to 0"):
        run_ablation([Variant("bad", cks["no_rtc"], "rtc")], ["press_button"], 1, tmp_path / "bad", max_time_s=1.0)
    res = run_ablation([Variant("rtc", cks["rtc"], "rtc"), Variant("no-rtc", cks["no_rtc"], "naive")], ["press_button"], 1,
                       tmp_path / "out", max_time_s=2.0)
    rows = res["variants"]
    assert set(rows) == {"rtc", "no-rtc"}
    for r in rows.values():
        assert r["policy_steps"] > 40 and r["pauses"] == 0 and r["jerk_inside"] > 0
    assert json.loads((tmp_path / "out" / "ablation.json").read_text())["delay"] == 4
    assert "| no-rtc | naive |" in (tmp_path / "out" / "ablation.md").read_text()
    for v in ("rtc", "no-rtc"):
        assert (tmp_path / "out" / v / "results.json").is_file()
