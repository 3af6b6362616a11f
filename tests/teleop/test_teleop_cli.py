"""``egosteer teleop collect``: scripted demonstrations with a summary, shards written, export."""

from typer.testing import CliRunner

from services.teleop.cli import app


def test_collect_writes_shards_and_prints_a_summary(tmp_path):
    r = CliRunner().invoke(app, ["collect", "--task", "press_button", "--episodes", "1", "--out", str(tmp_path / "d"),
                                 "--width", "96", "--height", "72", "--lerobot", str(tmp_path / "lr")])
    assert r.exit_code == 0, r.output
    assert "press_button" in r.output and "demonstrations/min" in r.output
    assert list((tmp_path / "d").glob("*.tar"))
    assert (tmp_path / "lr" / "meta" / "info.json").is_file()


def test_collect_rejects_unknown_tasks():
    r = CliRunner().invoke(app, ["collect", "--task", "juggle", "--episodes", "1"])
    assert r.exit_code != 0 and "juggle" in r.output


def test_collect_interleaves_tasks_so_every_shard_mixes_them(tmp_path):
    """Seed-major order: a trainer reading shards in sequence never sees one task for a whole shard."""
    from services.teleop.collect import collect
    from shared.episode import read_shard

    s = collect(["press_button", "lift_box"], 2, out_dir=tmp_path, image_size=(48, 36), episodes_per_shard=2)
    assert [(r.task, r.seed) for r in s.results] == [("press_button", 0), ("lift_box", 0),
                                                     ("press_button", 1), ("lift_box", 1)]
    kept = [r.task for r in s.results if r.success]
    assert len(kept) == 4, s.results  # both tasks are >= 98 % scripted: these seeds succeed
    for shard in s.shards:
        assert {e.key.split("_s")[0] for e in read_shard(shard)} == {"press_button", "lift_box"}


def test_collect_perturbed_openings_of_many_scenes(tmp_path):
    """``--perturb`` with ``--max-time --keep-failures``: the first seconds of each scene, disturbed, kept."""
    from services.teleop.recorder import read_robot_shard

    out = tmp_path / "o"
    r = CliRunner().invoke(app, ["collect", "--task", "pick_up_object", "--episodes", "2", "--out", str(out),
                                 "--width", "48", "--height", "36", "--perturb", "0.015", "--max-time", "1.0",
                                 "--keep-failures"])
    assert r.exit_code == 0, r.output
    eps = [e for s in sorted(out.glob("*.tar")) for e in read_robot_shard(str(s))]
    assert len(eps) == 2
    for e in eps:
        assert len(e.episode) == 30, "1 s at 30 Hz"
        assert e.robot["reason"] == "timeout" and e.robot["perturbation_sigma_m"] == 0.015


def test_collect_refuses_bad_perturbation_and_cut():
    for args in (["--perturb", "-0.1"], ["--max-time", "0"], ["--perturb", "0.01", "--bus"], ["--approach", "dive"],
                 ["--approach", "sweep", "--bus"]):
        r = CliRunner().invoke(app, ["collect", "--task", "press_button", "--episodes", "1", *args])
        assert r.exit_code != 0, args


def test_collect_sweep_approach_is_recorded(tmp_path):
    """``--approach sweep``: the operator comes down onto the press without stopping; the shards say so."""
    from services.teleop.recorder import read_robot_shard

    out = tmp_path / "s"
    r = CliRunner().invoke(app, ["collect", "--task", "press_button", "--episodes", "1", "--out", str(out),
                                 "--width", "48", "--height", "36", "--approach", "sweep"])
    assert r.exit_code == 0, r.output
    (e,) = [e for s in sorted(out.glob("*.tar")) for e in read_robot_shard(str(s))]
    assert e.robot["success"] and e.robot["status"]["approach"] == "sweep"
