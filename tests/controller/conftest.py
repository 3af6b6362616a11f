"""Shared fixtures for the controller tests (models are built once per session: ~0.3 s each)."""

import pytest


@pytest.fixture(scope="session")
def retargeter():
    from services.controller.hand import HandRetargeter

    return HandRetargeter()


@pytest.fixture(scope="session")
def calibration():
    from services.controller.calibration import HandEyeCalibration

    return HandEyeCalibration.factory()
