"""Where the policy meets a world: every simulator and robot stack the client drives, each in its own folder with
its own install extra, beside the one contract they share. The core client (``atlasvla_client`` above this folder)
stays the RPC library; nothing here is imported by it.

- :mod:`.environment`: the typed contract (`Environment`, `check_observation`) every environment implements;
- :mod:`.closed_loop`: `drive_episode`, the one control loop (observe, step the service, execute the chunk);
- :mod:`.demonstrations`: the project's demonstration files (one HDF5 file per episode), written torch-free;
- :mod:`.pybullet`: the project's pybullet Panda tabletop and its scripted expert (extra ``pybullet``);
- :mod:`.libero`: LIBERO (its own venv, ``make libero-venv``; extra ``libero``);
- :mod:`.lerobot`: LeRobot robots and datasets (its own venv, ``make lerobot-venv``; extra ``lerobot``).

docs/environments.md says how to add one.
"""

from __future__ import annotations

from typing import Dict

from atlasvla_client._lazy import lazy_exports

_EXPORTS: Dict[str, str] = {
    "Environment": "environment",
    "EnvObservation": "environment",
    "check_observation": "environment",
    "LoopRecord": "closed_loop",
    "drive_episode": "closed_loop",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
