"""LIBERO suites as closed-loop episodes through the policy service (extra ``atlasvla-client[libero]``;
LIBERO itself comes from ``scripts/libero_venv.sh``, in a venv of its own).

Modules: :mod:`.env` (``LiberoEnv``: wrist RGB-D, intrinsics, T_h2e and poses in the service's
conventions), :mod:`.actions` (DELTA_EE -> OSC_POSE mapping), :mod:`.bridge` (one episode against any
:class:`~atlasvla_client.protocol.EpisodeClient`), :mod:`.run` (suites x initial states, results JSON),
:mod:`.cli` (``python -m atlasvla_client.envs.libero eval | replay``). Never imports torch; LIBERO and
robosuite are imported when an env is built, so importing this package needs neither.
"""

from __future__ import annotations

from typing import Dict

from atlasvla_client._lazy import lazy_exports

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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
