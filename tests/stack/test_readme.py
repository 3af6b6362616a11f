"""The README's claims stay true: its task table matches the registry, its commands exist."""

import re


def test_readme_task_table_matches_registry(repo_root):
    from services.simulator.docs import render_tasks_md

    readme = (repo_root / "README.md").read_text()
    rows = [line for line in render_tasks_md().splitlines() if line.startswith("| `")]
    assert rows and all(row in readme for row in rows), "regenerate the README's task table from services/simulator/docs.py"


def test_readme_commands_exist(repo_root):
    from services.cli import _mount_subapps, app

    _mount_subapps()
    names = {c.name or c.callback.__name__ for c in app.registered_commands} | {g.name for g in app.registered_groups}
    readme = (repo_root / "README.md").read_text()
    used = set(re.findall(r"egosteer ([a-z][a-z-]+)", readme))
    assert used and used <= names, f"README mentions unknown commands: {used - names}"
    makefile = (repo_root / "Makefile").read_text()
    assert "demo:" in makefile and "test:" in makefile
