"""Fixtures for the simulator tests: one renderer-free and one rendering simulator per session."""

from __future__ import annotations

import pytest

from services.simulator.core import Simulator


@pytest.fixture(scope="session")
def sim_norender() -> Simulator:
    s = Simulator(image_size=None)
    yield s
    s.close()


@pytest.fixture(scope="session")
def sim_render() -> Simulator:
    s = Simulator(image_size=(320, 240))
    yield s
    s.close()
