import numpy as np
import pytest

import twin


def pytest_collection_modifyitems(items):
    """The ``slow`` cases first (stable order), so that with ``-n 2`` (``make test``) the learning
    tests start at once on both workers instead of meeting on one at the end; order only."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture
def small_env():
    """A 4-drone, 100-step env on the normal scenario."""
    return twin.make_env("normal", n_drones=4, max_steps=100)


def random_actions(env, rng: np.random.Generator) -> dict:
    return {a: rng.uniform(-1, 1, twin.ACTION_DIM).astype(np.float32) for a in env.agents}


def place(env, i: int, xy, agl_m: float) -> None:
    """Teleport drone i (sets the pymunk body and the altitude state)."""
    env.world.place(i, xy, agl_m)
