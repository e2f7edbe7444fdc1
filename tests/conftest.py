import pytest

from hydrapos.params import load_preset


@pytest.fixture(scope="session")
def dn20():
    return load_preset("paper-dn20")


@pytest.fixture(scope="session")
def dn10():
    return load_preset("paper-dn10")
