"""Procedure fixtures: the step model of the repository's URDF and default config."""

from __future__ import annotations

import pytest

from needled.kinematics.model import RobotModel
from needled.kinematics.settings import KinematicsConfig
from needled.kinematics.steps import StepModel


@pytest.fixture(scope="session")
def steps() -> StepModel:
    return StepModel.from_config(KinematicsConfig(), RobotModel.load())
