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
