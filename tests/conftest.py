"""Shared test set-up: hypothesis profiles and float64 switching.

Tests run in float32 (the precision the model trains in) unless they compare against a
float64 reference: those take the `x64` fixture or enter `jax.enable_x64(True)`.
"""

import os

import jax
import pytest
from hypothesis import HealthCheck, settings

# CI draws fewer examples; a developer can ask for more with HYPOTHESIS_PROFILE=thorough.
settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile("thorough", max_examples=1000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture
def x64():
    """Computes in float64 for the duration of a test (comparisons with float64 oracles)."""
    with jax.enable_x64(True):
        yield
