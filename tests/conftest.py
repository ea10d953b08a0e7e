import pytest

from fourdvla.synthetic import synthetic_episode


@pytest.fixture(scope="session")
def episode():
    """Twelve synthetic calibrated RGB-D observations with agentview and wrist cameras."""
    return synthetic_episode(steps=12, size=(96, 128))
