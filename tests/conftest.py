"""Session-wide simulated blocks for the end-to-end tests (each is written once)."""

from __future__ import annotations

import pytest
from helpers import STANDARD_SEEDS, make_exact, small_block

from krarup.simulate import simulate


@pytest.fixture(scope="session")
def blocks_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("blocks")


@pytest.fixture(scope="session")
def standard_blocks(blocks_dir):
    """Seed -> folder of a default 3 x 8 block with planted errors (mm)."""
    return {seed: _sim(blocks_dir / f"std{seed}", seed) for seed in STANDARD_SEEDS}


@pytest.fixture(scope="session")
def standard_block(standard_blocks):
    return standard_blocks[STANDARD_SEEDS[0]]


@pytest.fixture(scope="session")
def pixel_block(blocks_dir):
    """The block of seed 1 in pixels."""
    return _sim(blocks_dir / "px1", 1, image_unit="px")


@pytest.fixture(scope="session")
def clean_block(blocks_dir):
    """A noisy block without planted errors (2 x 6 images)."""
    return _sim(
        blocks_dir / "clean",
        21,
        strips=2,
        images_per_strip=6,
        image_errors=0,
        two_ray_errors=0,
        control_errors=0,
    )


@pytest.fixture(scope="session")
def exact_block(blocks_dir):
    """A noise-free block without errors, observations and control at full precision,
    approximations perturbed (the simulator's default)."""
    folder = blocks_dir / "exact"
    simulate(
        folder,
        seed=7,
        strips=2,
        images_per_strip=6,
        noise=False,
        image_errors=0,
        two_ray_errors=0,
        control_errors=0,
    )
    make_exact(folder)
    return folder


@pytest.fixture(scope="session")
def small_src(blocks_dir):
    """A small valid project (2 x 4 images) to copy and corrupt."""
    folder = blocks_dir / "small"
    small_block(folder)
    return folder


def _sim(folder, seed, **options):
    simulate(folder, seed=seed, **options)
    return folder
