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
