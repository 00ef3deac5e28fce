"""Shared fixtures: the nominal model and solvers are built once per session (read-only)."""

from __future__ import annotations

import pytest

from needled.kinematics.ik import ClosedFormIK
from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig


@pytest.fixture(scope="session")
def model() -> RobotModel:
    return RobotModel.load()


@pytest.fixture(scope="session")
def cfg() -> KinematicsConfig:
    return KinematicsConfig()


@pytest.fixture()
def ik(model: RobotModel, cfg: KinematicsConfig) -> ClosedFormIK:
    return ClosedFormIK(model, cfg)
