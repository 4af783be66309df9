import numpy as np
import pytest

from sn.geometry.patches import PatchParams, random_patch
from sn.geometry.sources import load_cgal_mesh, prepare_source


@pytest.fixture(scope="session")
def camel():
    """The CGAL camel, normalised and remeshed as a temporal source."""
    return prepare_source(*load_cgal_mesh("camel"))


@pytest.fixture(scope="session")
def patches(camel):
    """Three real open patches of different sizes."""
    rng = np.random.default_rng(3)
    V, F = camel
    return [random_patch(V, F, rng, PatchParams(rings=rings, target_vertices=target, min_vertices=30))
            for rings, target in ((6, 120), (9, 200), (12, 330))]


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """One data cache for the runs of all test files (the smoke data is generated once)."""
    return tmp_path_factory.mktemp("cache")
