import os

# Under pytest-xdist (``make test`` runs two workers) each worker compiles into a numba cache of its
# own: numba keeps one index file per function, and two processes saving different signatures of
# one function at the same moment can leave an index entry naming the other's code
# (numba.core.caching.IndexDataCacheFile.save numbers its data files from the index it read).
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if _WORKER:
    _BASE = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(os.path.dirname(os.path.dirname(__file__)),
                                                              ".numba-cache")
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(_BASE, _WORKER)

import pytest  # noqa: E402

from hydrapos.params import load_preset  # noqa: E402


@pytest.fixture(scope="session")
def dn20():
    return load_preset("paper-dn20")


@pytest.fixture(scope="session")
def dn10():
    return load_preset("paper-dn10")
