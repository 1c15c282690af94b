"""LIBERO suites as closed-loop episodes through the policy service (extra ``atlasvla-client[libero]``;
LIBERO itself comes from ``scripts/libero_venv.sh``, in a venv of its own).

Modules: :mod:`.env` (``LiberoEnv``: wrist RGB-D, intrinsics, T_h2e and poses in the service's
conventions), :mod:`.actions` (DELTA_EE -> OSC_POSE mapping), :mod:`.bridge` (one episode against any
:class:`~atlasvla_client.protocol.EpisodeClient`), :mod:`.run` (suites x initial states, results JSON),
:mod:`.cli` (``python -m atlasvla_client.libero eval | replay``). Never imports torch; LIBERO and
robosuite are imported when an env is built, so importing this package needs neither.
"""

from __future__ import annotations

import importlib
from typing import Any, Dict, List

_EXPORTS: Dict[str, str] = {
    "CameraIntrinsics": "env",
    "LiberoEnv": "env",
    "SUITES": "env",
    "OscPoseMapping": "actions",
    "LiberoEpisodeResult": "bridge",
    "run_libero_episode": "bridge",
    "MAX_STEPS": "run",
    "evaluate": "run",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(_EXPORTS))
