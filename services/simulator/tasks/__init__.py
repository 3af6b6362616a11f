"""The task suite: a registry of seeded tabletop tasks over the paper's seven categories.

``TASKS`` maps a task name to its class; :func:`make_task` builds one episode's task from a name and
a seed with clear errors for unknown names and bad seeds.
"""

from __future__ import annotations

from services.simulator.tasks import bimanual, contact, nonprehensile, pnp, reorient
from services.simulator.tasks.base import Category, Instructions, Task, World

TASKS: dict[str, type[Task]] = {
    cls.name: cls for module in (pnp, nonprehensile, reorient, bimanual, contact) for cls in module.TASKS
}

#: Seeds are non-negative integers below 2**63 (numpy's SeedSequence accepts them; JSON carries them exactly).
MAX_SEED = 2**63 - 1


class UnknownTask(ValueError):
    """Raised for a task name that is not in the registry; the message lists the valid names."""

    def __init__(self, name: object) -> None:
        super().__init__(f"unknown task {name!r}; valid tasks: {', '.join(sorted(TASKS))}")
        self.name = name


class InvalidSeed(ValueError):
    """Raised for a seed that is not an integer in [0, 2**63 - 1]."""


def validate_seed(seed: object) -> int:
    # bool is an int subclass; True as a seed is almost certainly a bug upstream.
    if isinstance(seed, bool) or not isinstance(seed, int):
        try:
            import numpy as np

            if isinstance(seed, np.integer):
                seed = int(seed)
            else:
                raise TypeError
        except TypeError:
            raise InvalidSeed(f"seed must be an integer in [0, {MAX_SEED}], got {seed!r}") from None
    assert isinstance(seed, int)
    if not 0 <= seed <= MAX_SEED:
        raise InvalidSeed(f"seed must be an integer in [0, {MAX_SEED}], got {seed}")
    return seed


def make_task(name: str, seed: int) -> Task:
    if not isinstance(name, str) or name not in TASKS:
        raise UnknownTask(name)
    return TASKS[name](validate_seed(seed))


__all__ = ["Category", "Instructions", "InvalidSeed", "MAX_SEED", "TASKS", "Task", "UnknownTask", "World", "make_task",
           "validate_seed"]
