"""The simulator tests need pybullet (the client's [pybullet] extra); `make_env` is in tests/conftest.py."""

import pytest

pytest.importorskip("pybullet")
