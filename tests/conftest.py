import os

import pytest

os.environ.setdefault("CI", "1")  # keeps Rerun's analytics quiet


@pytest.fixture(scope="session")
def dungeon():
    from world.maps import generate_dungeon

    return generate_dungeon(3)
