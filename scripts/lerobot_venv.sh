#!/usr/bin/env bash
# Create the LeRobot venv: LeRobot 0.7.1 with its `kinematics` (placo), `dataset` (LeRobotDataset: pyarrow, PyAV,
# torchcodec) and `remote` (eclipse-zenoh, msgpack: lerobot-rollout's remote inference) extras, the torch-free client
# with its `pybullet` and `lerobot` extras, and the simulated Panda robot plugin (client/lerobot_robot_atlasvla_panda, so that
# `--robot.type=atlasvla_panda` works through LeRobot's factory). It lives apart from the main venv: LeRobot 0.7.1
# needs Python >= 3.12 and brings its own torch (the CUDA build from PyPI, about 5.8 GB installed).
#   scripts/lerobot_venv.sh [DIR]    DIR defaults to .venv-lerobot at the repository root
# Environment: PYTHON312 (a Python 3.12 interpreter); else `python3.12` on PATH, else `pyenv prefix 3.12`.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="${1:-$root/.venv-lerobot}"

is_py312() {  # a pyenv shim exists on PATH even when it cannot run that version: run it to be sure
  "$1" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' >/dev/null 2>&1
}

find_python312() {
  if [ -n "${PYTHON312:-}" ]; then
    if is_py312 "$PYTHON312"; then
      echo "$PYTHON312"
      return 0
    fi
    echo "lerobot_venv.sh: PYTHON312=$PYTHON312 is not a working Python 3.12 interpreter" >&2
    return 1
  fi
  if command -v python3.12 >/dev/null 2>&1 && is_py312 python3.12; then
    command -v python3.12
    return 0
  fi
  if command -v pyenv >/dev/null 2>&1; then
    local prefix
    if prefix="$(pyenv prefix 3.12 2>/dev/null)" && is_py312 "$prefix/bin/python3.12"; then
      echo "$prefix/bin/python3.12"
      return 0
    fi
  fi
  echo "lerobot_venv.sh: no Python 3.12 found (LeRobot 0.7.1 requires Python >= 3.12):" \
    "set PYTHON312=/path/to/python3.12, put python3.12 on PATH, or install it with pyenv (pyenv install 3.12)" >&2
  return 1
}

python="$(find_python312)"
echo "lerobot venv: $venv from $python"
"$python" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet "lerobot[kinematics,dataset,remote]==0.7.1" -e "$root/client[pybullet,lerobot]" \
  -e "$root/client/lerobot_robot_atlasvla_panda"
"$venv/bin/python" -m pip check
"$venv/bin/python" -c "import lerobot, placo, atlasvla_client.envs.lerobot.bridge, lerobot_robot_atlasvla_panda
from lerobot.model.kinematics import RobotKinematics
from lerobot.datasets.lerobot_dataset import LeRobotDataset
print('lerobot venv ready: lerobot', lerobot.__version__)"
