"""The `atlasvla` command and the install boundary between the server and the training tools."""

from __future__ import annotations

import subprocess
import sys
from importlib import metadata

import pytest

TRAINING_ONLY = ("h5py", "tqdm", "matplotlib")


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_server_distribution_requires_no_training_packages():
    reqs = metadata.requires("atlasvla") or []
    for name in TRAINING_ONLY:
        entries = [r for r in reqs if r.split(";")[0].strip().lower().startswith(name)]
        assert entries, f"{name} is missing from the [train] extra"
        assert all('extra == "train"' in r for r in entries), f"{name} is a base dependency: {entries}"


def test_serving_works_with_the_training_packages_absent():
    # each training-only package set to None in sys.modules: importing it fails as if it were not installed
    blocked = "".join(f"sys.modules[{m!r}] = None; " for m in TRAINING_ONLY)
    r = _run(
        f"import sys; {blocked}\n"
        "import atlasvla.cli, atlasvla.server.serve, atlasvla.server.servicer, atlasvla.server.lifecycle\n"
        "from atlasvla.server.settings import ServerSettings\n"
        "from atlasvla.server.policy_loading import load_policy\n"
        "policy = load_policy(ServerSettings())\n"
        "print('loaded', policy.config.preset)"
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "loaded tiny"


@pytest.mark.parametrize(
    "argv", [["collect", "--help"], ["train", "--data", "{tmp}", "--out", "{tmp}/out"], ["compare", "--help"]]
)
def test_training_command_without_the_extra_says_how_to_install_it(argv, tmp_path):
    argv = [a.format(tmp=tmp_path) for a in argv]
    # every training-only package set to None in sys.modules: importing one fails as if it were not installed
    blocked = "".join(f"sys.modules[{m!r}] = None; " for m in TRAINING_ONLY)
    r = _run(f"import sys; {blocked}\nfrom atlasvla.cli import main\nmain({argv!r})")
    if argv[0] == "compare":  # compare reads JSON only: it needs no extra
        assert r.returncode == 0 and "usage" in r.stdout
        return
    assert r.returncode == 2
    assert "atlasvla[train]" in r.stderr and "h5py" in r.stderr
    assert "Traceback" not in r.stderr


def test_unknown_command_lists_every_command():
    r = subprocess.run(
        [sys.executable, "-m", "atlasvla.cli", "no-such-command"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2
    for name in ("info", "serve", "collect", "train", "train-expert", "eval", "compare", "demo"):
        assert name in r.stdout + r.stderr


def run_into_a_closed_pipe(cmd: list[str]) -> subprocess.CompletedProcess:
    """`cmd` with its stdout a pipe whose reader has already left (as `cmd | head -0`): every write fails."""
    import os

    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run(cmd, stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)


def test_a_reader_that_leaves_the_pipe_ends_the_command_quietly():
    done = run_into_a_closed_pipe([sys.executable, "-m", "atlasvla.cli", "info", "--preset", "tiny"])
    assert done.returncode == 141, done.stderr[-2000:]  # 128 + SIGPIPE, as a shell tool ends
    assert "Traceback" not in done.stderr and "BrokenPipeError" not in done.stderr and "Exception" not in done.stderr
