"""A throwaway PKI for the TLS tests, made with the openssl CLI: a CA and the certificates it signed."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Mapping


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_pki(directory: Path, *, ca_cn: str, leaves: Mapping[str, tuple[str, str]], suffix: str = ".pem") -> Path:
    """Writes a CA and its certificates into ``directory`` (returned).

    ``ca.key`` and ``ca{suffix}``: a self-signed CA with common name ``ca_cn``. For each ``name: (cn, extension)``
    of ``leaves``: ``name.key`` and ``name{suffix}``, a certificate for common name ``cn`` signed by the CA, with
    the one-line X.509 ``extension`` (e.g. ``subjectAltName=DNS:localhost``). Valid for two days.
    """
    d = directory
    ca_cert = f"ca{suffix}"
    openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        ca_cert,
        "-days",
        "2",
        "-subj",
        f"/CN={ca_cn}",
        cwd=d,
    )
    for name, (cn, extension) in leaves.items():
        (d / f"{name}.ext").write_text(extension + "\n")
        openssl(
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            f"{name}.key",
            "-out",
            f"{name}.csr",
            "-subj",
            f"/CN={cn}",
            cwd=d,
        )
        openssl(
            "x509",
            "-req",
            "-in",
            f"{name}.csr",
            "-CA",
            ca_cert,
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            f"{name}{suffix}",
            "-days",
            "2",
            "-extfile",
            f"{name}.ext",
            cwd=d,
        )
    return d
