"""LIBERO tests: the LIBERO parts run in their own venv (``scripts/libero_venv.sh``: LIBERO pins numpy 1.26 and
never sits beside torch), as subprocesses of this test environment; the tests check what those write.

Without the venv the tests skip, unless ``ATLASVLA_LIBERO_TESTS=1``: then a missing venv is a failure, so a run
that means to test LIBERO never skips it silently. ``ATLASVLA_LIBERO_VENV`` points at a venv elsewhere
(default ``.venv-libero`` at the repository root).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Sequence

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
REQUIRED = os.environ.get("ATLASVLA_LIBERO_TESTS") == "1"
SETUP = "scripts/libero_venv.sh (make libero-venv)"


def missing(reason: str) -> None:
    """Skip the test, or fail it when the LIBERO tests are required (``ATLASVLA_LIBERO_TESTS=1``)."""
    if REQUIRED:
        pytest.fail(f"ATLASVLA_LIBERO_TESTS=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def _venv() -> Path:
    return Path(os.environ.get("ATLASVLA_LIBERO_VENV", ROOT / ".venv-libero"))


def libero_env() -> Dict[str, str]:
    """The environment of a process in the libero venv."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    env.pop("PYTHONPATH", None)  # the libero venv has its own site-packages, the client installed editable
    return env


@pytest.fixture(scope="session")
def libero_python() -> str:
    """The libero venv's interpreter, checked to import LIBERO and this checkout's client."""
    python = _venv() / "bin" / "python"
    if not python.exists():
        missing(f"no LIBERO venv at {_venv()}; create it with {SETUP}")
    probe = subprocess.run(
        [str(python), "-c", "import libero.libero, robosuite, atlasvla_client.envs.libero as m; print(m.__file__)"],
        capture_output=True,
        text=True,
        env=libero_env(),
        stdin=subprocess.DEVNULL,
        timeout=300,
    )
    if probe.returncode != 0:
        missing(f"the LIBERO venv {_venv()} cannot import LIBERO: {probe.stderr.strip()[-500:]}")
    here = (ROOT / "client" / "atlasvla_client" / "envs" / "libero").resolve()
    if Path(probe.stdout.strip().splitlines()[-1]).resolve().parent != here:
        missing(f"the LIBERO venv {_venv()} imports another atlasvla_client; recreate it with {SETUP}")
    return str(python)


@pytest.fixture(scope="session")
def run_libero(libero_python: str) -> Callable[..., subprocess.CompletedProcess]:
    """``run_libero(*args, timeout=...)``: ``python -m atlasvla_client.envs.libero ARGS`` in the libero venv; fails the
    test (with its output) unless it exits 0."""

    def run(*args: str, timeout: float = 600.0) -> subprocess.CompletedProcess:
        cmd = [libero_python, "-m", "atlasvla_client.envs.libero", *args]
        proc = subprocess.run(
            cmd, capture_output=True, text=True, env=libero_env(), stdin=subprocess.DEVNULL, timeout=timeout, cwd=ROOT
        )
        if proc.returncode != 0:
            pytest.fail(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
        return proc

    return run


@pytest.fixture(scope="session")
def replay(
    run_libero: Callable[..., subprocess.CompletedProcess], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Callable[..., Dict[str, np.ndarray]]]:
    """``replay(actions, *flags)`` -> the arrays ``python -m atlasvla_client.envs.libero replay`` saved for
    LIBERO-Object task 0, initial state 0, after executing ``actions`` (a ``[T, 7]`` list; results are cached per
    call)."""
    cache: Dict[str, Dict[str, np.ndarray]] = {}
    root = tmp_path_factory.mktemp("libero-replay")

    def do(actions: Sequence[Sequence[float]], *flags: str) -> Dict[str, np.ndarray]:
        acts = np.asarray(actions, dtype=np.float64).reshape(-1, 7)
        key = f"{acts.tobytes().hex()}|{' '.join(flags)}"
        if key not in cache:
            n = len(cache)
            args: List[str] = ["replay", "--suite", "libero_object", "--task", "0", "--init-state", "0"]
            if len(acts):
                np.save(root / f"actions{n}.npy", acts)
                args += ["--actions", str(root / f"actions{n}.npy")]
            out = root / f"obs{n}.npz"
            run_libero(*args, *flags, "--out", str(out))
            with np.load(out, allow_pickle=False) as z:
                cache[key] = {k: z[k] for k in z.files}
        return cache[key]

    yield do


def _segment(n: int, action: Sequence[float]) -> List[List[float]]:
    return [list(action) for _ in range(n)]


#: A scripted motion from LIBERO-Object task 0's initial state 0 (after settling), DELTA_EE actions:
#: steps 0-9 move +3 mm along base x each (3 cm), 10-14 hold; 15-24 turn +0.02 rad about base z each (0.2 rad),
#: 25-29 hold; 30-44 close the gripper. ``ee_pose[k]`` of a replay is the pose after ``k`` actions.
MOTION: List[List[float]] = (
    _segment(10, [0.003, 0, 0, 0, 0, 0, 0])
    + _segment(5, [0, 0, 0, 0, 0, 0, 0])
    + _segment(10, [0, 0, 0, 0, 0, 0.02, 0])
    + _segment(5, [0, 0, 0, 0, 0, 0, 0])
    + _segment(15, [0, 0, 0, 0, 0, 0, 1])
)
