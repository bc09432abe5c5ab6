import pytest


@pytest.fixture(scope="session")
def small_demos(tmp_path_factory):
    """The recipe tests' shared demo folder (two tasks, two demos each at 64 px): the first recipe run collects it,
    every later one with the same data settings reuses it."""
    return tmp_path_factory.mktemp("small_demos") / "demos"
