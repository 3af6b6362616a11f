"""`egosteer policy ensure`: the stack's init step keeps, copies, or refreshes the served checkpoint."""

from typer.testing import CliRunner


def _checkpoint(path, seed, recipe=True, overwrite=False):
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint

    cfg = get_config("egosteer-tiny")
    save_checkpoint(path, build_model(cfg, seed=seed), default_transform(cfg), metadata={"step": seed}, overwrite=overwrite)
    if recipe:
        (path / "recipe.json").write_text('{"name": "test"}')
    return path


def test_ensure_copies_keeps_and_refreshes_a_recipe_copy(tmp_path):
    from services.policy.cli import app

    run = lambda: CliRunner().invoke(app, ["ensure", "--out", str(tmp_path / "out"), "--from", str(tmp_path / "src"), "--no-build"])  # noqa: E731
    src = _checkpoint(tmp_path / "src", seed=0)
    r = run()
    assert r.exit_code == 0 and "copied" in r.output
    assert run().output.strip().endswith("leaving it")
    _checkpoint(src, seed=1, overwrite=True)  # the committed weights changed (a new recipe build)
    r = run()
    assert "updating it" in r.output and "copied" in r.output
    assert (tmp_path / "out" / "model.safetensors").read_bytes() == (src / "model.safetensors").read_bytes()


def test_ensure_never_replaces_a_checkpoint_put_there_by_hand(tmp_path):
    from services.policy.cli import app

    _checkpoint(tmp_path / "src", seed=0)
    mine = _checkpoint(tmp_path / "out", seed=5, recipe=False)
    before = (mine / "model.safetensors").read_bytes()
    r = CliRunner().invoke(app, ["ensure", "--out", str(mine), "--from", str(tmp_path / "src"), "--no-build"])
    assert r.exit_code == 0 and "leaving it" in r.output
    assert (mine / "model.safetensors").read_bytes() == before
