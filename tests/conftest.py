import numpy as np
import pytest

from d3dmm.io.builtin import build_builtin_model


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory):
    # Tests must not read or fill the user's model cache.
    import os

    old = os.environ.get("D3DMM_CACHE_DIR")
    os.environ["D3DMM_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    yield
    if old is None:
        os.environ.pop("D3DMM_CACHE_DIR", None)
    else:
        os.environ["D3DMM_CACHE_DIR"] = old


@pytest.fixture(autouse=True, scope="session")
def _one_thread_per_worker():
    # Under pytest-xdist each worker takes one core: thread pools that spread over every core
    # would make the workers contend for them (slower than one process).
    import os

    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield
        return
    from threadpoolctl import threadpool_limits

    from d3dmm.render.renderer import set_raycast_threads

    previous = set_raycast_threads(1)
    with threadpool_limits(limits=1):
        yield
    set_raycast_threads(previous)


@pytest.fixture(scope="session")
def small_model():
    """A coarse built-in model (fast to build) for tests that need any model."""
    return build_builtin_model(seed=3, n_identities=40, spacing_mm=3.0)


@pytest.fixture(scope="session")
def default_model():
    """The default built-in model (about 6k vertices, 200 identities)."""
    return build_builtin_model()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
