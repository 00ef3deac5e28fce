"""Vision fixtures: the repository URDF's markers and one shared simulated camera."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from needled.sim.render import SimRenderer
from needled.sim.settings import SimCameraConfig
from needled.vision.detect import ColourBands, MarkerClass
from needled.vision.markers import MarkerModel
from needled.vision.settings import VisionConfig

URDF = Path(__file__).resolve().parents[2] / "urdf" / "needle_robot.urdf"


@pytest.fixture(scope="session")
def markers() -> MarkerModel:
    return MarkerModel.from_urdf(URDF)


@pytest.fixture(scope="session")
def vcfg() -> VisionConfig:
    return VisionConfig()


@pytest.fixture(scope="session")
def bands(vcfg: VisionConfig) -> ColourBands:
    return ColourBands(vcfg.colours)


@pytest.fixture(scope="session")
def classes(markers: MarkerModel, bands: ColourBands) -> list[MarkerClass]:
    return [MarkerClass(s.name, bands.classify_rgba(s.rgba), s.radius_m) for s in markers.specs]


@pytest.fixture(scope="session")
def renderer_factory(markers: MarkerModel) -> Callable[..., SimRenderer]:
    cache: dict[tuple, SimRenderer] = {}

    def make(seed: int = 3, **overrides: object) -> SimRenderer:
        key = (seed, tuple(sorted(overrides.items())))
        if key not in cache:
            cache[key] = SimRenderer(SimCameraConfig(**overrides), markers.copy(), seed=seed)
        return cache[key]

    return make


@pytest.fixture
def record_config(tmp_path: Path) -> Path:
    """The shipped config as a file for ``needled record`` in simulation: its journal in
    ``tmp_path``, its URDF by absolute path (the file lives outside the repository)."""
    root = URDF.parents[1]
    conf = tmp_path / "config.toml"
    conf.write_text(
        (root / "config.toml")
        .read_text()
        .replace('path = "var/journal.sqlite3"', f'path = "{tmp_path}/journal.sqlite3"')
        .replace('urdf_path = "urdf/', f'urdf_path = "{root}/urdf/')
    )
    return conf
