#!/usr/bin/env python3
"""Build the server image on a host without registry access, from a local wheelhouse.

    scripts/build_image.py [--tag atlasvla-server] [--base-image NAME] [--no-cache]

1. The base image: ``--base-image`` if given, else ``scripts/local_base_image.sh`` makes (or reuses) a local
   stand-in for ``python:3.11-slim``.
2. The wheels the image installs (torch pinned by constraints.txt, CPU build, and every dependency of ``./client``
   and ``.``, no extras) are downloaded with this host's pip into ``$ATLASVLA_CACHE_DIR/wheels`` (default
   ``/var/cache/atlasvla``, else ``~/.cache/atlasvla``); skipped while the requirements are unchanged.
3. They are served as a PEP 503 index on 127.0.0.1 (see ``serve_index`` for the port) for the duration of
   ``docker build --network host --build-arg TORCH_INDEX_URL=... --build-arg PIP_INDEX_URL=...``: first the build
   stage alone, tagged ``TAG:build`` (``NAME:T-build`` for a tag ``NAME:T``) so that its cached layers survive
   ``docker image prune``, then the image.

Prints the build time and the image size. Needs a running dockerd; ``DOCKER_BUILDKIT=0`` (the classic builder) is
used unless the environment sets it, since the buildx plugin may be missing.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import html
import http.server
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BASE = "atlasvla-base:bookworm-py311"


def cache_dir() -> Path:
    """``$ATLASVLA_CACHE_DIR``, else /var/cache/atlasvla when writable, else ~/.cache/atlasvla."""
    configured = os.environ.get("ATLASVLA_CACHE_DIR")
    candidates = [Path(configured)] if configured else [Path("/var/cache/atlasvla")]
    candidates.append(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "atlasvla")
    for path in candidates:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(path, os.W_OK):
            return path
    raise SystemExit("build_image.py: no writable cache directory (set ATLASVLA_CACHE_DIR)")


def torch_pin() -> str:
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.startswith("torch=="):
            return line.strip()
    raise SystemExit("build_image.py: constraints.txt pins no torch")


def _requirements_digest() -> str:
    digest = hashlib.sha256()
    for name in ("constraints.txt", "pyproject.toml", "client/pyproject.toml"):
        digest.update((ROOT / name).read_bytes())
    return digest.hexdigest()


def download_wheels(dest: Path, refresh: bool = False) -> None:
    """Every wheel the image installs, for this host's Python (the image's base must match it: cp311). Skipped when
    the requirements (constraints.txt and both pyproject.toml) are those of the last download, unless ``refresh``."""
    stamp = dest / ".requirements-sha256"
    if not refresh and stamp.exists() and stamp.read_text() == _requirements_digest():
        return
    dest.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable, "-m", "pip", "download", "--quiet", "--dest", str(dest),
        "--only-binary", ":all:", "-c", str(ROOT / "constraints.txt"),
        torch_pin(), "setuptools>=68", str(ROOT / "client"), str(ROOT),
    ]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if done.returncode != 0:
        sys.stderr.write(done.stdout)
        raise SystemExit(f"build_image.py: pip download failed ({done.returncode})")
    stamp.write_text(_requirements_digest())


def _project(filename: str) -> str:
    """PEP 503 normalised project name of a wheel or sdist file name."""
    stem = filename[: -len(".whl")] if filename.endswith(".whl") else re.sub(r"\.(tar\.gz|zip)$", "", filename)
    name = stem.split("-")[0] if filename.endswith(".whl") else stem.rsplit("-", 1)[0]
    return re.sub(r"[-_.]+", "-", name).lower()


def write_index(wheels: Path, index: Path) -> int:
    """A static PEP 503 ``simple/`` tree under ``index`` linking to the files in ``wheels``; returns the count."""
    files = sorted(p.name for p in wheels.iterdir() if p.name.endswith((".whl", ".tar.gz", ".zip")))
    if index.exists():
        shutil.rmtree(index)
    by_project: dict[str, list[str]] = {}
    for name in files:
        if _project(name) in ("atlasvla", "atlasvla-client"):  # built from the context, never from the index
            continue
        by_project.setdefault(_project(name), []).append(name)
    for project, names in by_project.items():
        page = index / "simple" / project / "index.html"
        page.parent.mkdir(parents=True)
        links = "".join(f'<a href="/files/{html.escape(n)}">{html.escape(n)}</a>\n' for n in names)
        page.write_text(f"<!DOCTYPE html>\n<html><body>\n{links}</body></html>\n")
    (index / "files").symlink_to(wheels.resolve(), target_is_directory=True)
    return len(files)


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


def serve_index(index: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    """Serve ``index`` on 127.0.0.1. The index URL is a build argument, and docker's layer cache keys on build
    arguments, so the same port is used every time ($ATLASVLA_WHEEL_INDEX_PORT, default 38765) unless it is taken,
    then a free one (that build reinstalls from scratch)."""
    handler = functools.partial(_QuietHandler, directory=str(index))
    try:
        httpd = http.server.ThreadingHTTPServer(
            ("127.0.0.1", int(os.environ.get("ATLASVLA_WHEEL_INDEX_PORT", 38765))), handler
        )
    except OSError:
        httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, name="wheel-index", daemon=True).start()
    return httpd, f"http://127.0.0.1:{httpd.server_address[1]}/simple"


def build_stage_tag(tag: str) -> str:
    """The build stage's tag beside the image's: atlasvla-server -> atlasvla-server:build, NAME:T -> NAME:T-build."""
    name = tag.rsplit("/", 1)[-1]
    return f"{tag}-build" if ":" in name else f"{tag}:build"


def image_size_bytes(tag: str) -> int:
    out = subprocess.run(["docker", "image", "inspect", "-f", "{{.Size}}", tag], check=True, capture_output=True)
    return int(out.stdout.decode().strip())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    ap.add_argument("--tag", default="atlasvla-server")
    ap.add_argument("--base-image", default=None, help=f"default: make {DEFAULT_BASE} with local_base_image.sh")
    ap.add_argument(
        "--no-cache", action="store_true", help="rebuild every layer (the build always runs with --network host)"
    )
    ap.add_argument("--refresh-wheels", action="store_true", help="download the wheels again")
    args = ap.parse_args(argv)

    base = args.base_image
    if base is None:
        base = DEFAULT_BASE
        subprocess.run([str(ROOT / "scripts" / "local_base_image.sh"), base], check=True)
    cache = cache_dir()
    t0 = time.monotonic()
    download_wheels(cache / "wheels", refresh=args.refresh_wheels)
    count = write_index(cache / "wheels", cache / "index")
    print(f"build_image: {count} wheels in {cache / 'wheels'} ({time.monotonic() - t0:.0f} s)", flush=True)
    httpd, url = serve_index(cache / "index")
    env = dict(os.environ)
    env.setdefault("DOCKER_BUILDKIT", "0")
    cmd = ["docker", "build", "--network", "host", "--build-arg", f"BASE_IMAGE={base}"]
    cmd += ["--build-arg", f"TORCH_INDEX_URL={url}", "--build-arg", f"PIP_INDEX_URL={url}"]
    if args.no_cache:
        cmd.append("--no-cache")
    t1 = time.monotonic()
    try:
        # the build stage under a tag of its own first, so that `docker image prune` keeps its layers (torch, the
        # dependencies) as the next build's cache; the image itself then reuses them
        subprocess.run([*cmd, "--target", "build", "-t", build_stage_tag(args.tag), str(ROOT)], check=True, env=env)
        subprocess.run([*cmd, "-t", args.tag, str(ROOT)], check=True, env=env)
    finally:
        httpd.shutdown()
        httpd.server_close()
    size = image_size_bytes(args.tag)
    print(f"build_image: {args.tag} built in {time.monotonic() - t1:.0f} s, {size / 1e6:.0f} MB", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
