"""TASKS.md is generated from the registry; this fails when they drift apart."""

from __future__ import annotations

from services.simulator.docs import TASKS_MD, render_tasks_md
from services.simulator.tasks import TASKS


def test_tasks_md_is_up_to_date():
    text = TASKS_MD.read_text()
    assert text == render_tasks_md(), "run `python -m services.simulator.docs` to regenerate TASKS.md"
    for name, cls in TASKS.items():
        assert f"`{name}`" in text and cls.success_rule in text
