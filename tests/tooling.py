"""Shared by the tests that need tools outside the Python environment (dockerd, prometheus, nginx).

Without the tool such a test skips, unless ``ATLASVLA_DEPLOY_TESTS=1`` (set by ``.ci/run``): then a missing tool is
a failure, so CI never skips them silently.
"""

from __future__ import annotations

import os
import socket

import pytest

REQUIRED = os.environ.get("ATLASVLA_DEPLOY_TESTS") == "1"


def missing(reason: str) -> None:
    """Skip the test, or fail it when the deployment tests are required (``ATLASVLA_DEPLOY_TESTS=1``)."""
    if REQUIRED:
        pytest.fail(f"ATLASVLA_DEPLOY_TESTS=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tools that cannot bind port 0 themselves)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
