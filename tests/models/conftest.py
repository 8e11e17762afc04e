"""Fixtures of the model-adapter tests: the optional `models` extra, and tiny random models.

Tests that need transformers take the `transformers` fixture. Without the package they are skipped
with the reason, except under CI (CI=true), where a missing package fails them.
"""

from __future__ import annotations

import importlib
import os

import pytest


def require(module: str):
    """Import `module`, or skip the test (fail it under CI=true) naming the extra that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        msg = f"{module} is not installed (pip install 'emboalign-viz[models]')"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="session")
def transformers():
    return require("transformers")
