"""Helpers of the cluster tests (tests/test_cluster.py): a test CA for Dask's own TLS (the
scheduler, the workers and the client share one leaf, as a small lab's cluster may), and
the Dask configuration a client takes it from."""
from __future__ import annotations

import os
from pathlib import Path

from zflock.net.security import _Authority, _key_pem, _pem


def dask_tls_files(where: Path, sans=("127.0.0.1", "localhost")) -> dict[str, str]:
    """ca.pem, node.pem, node.key (0600) of a fresh test CA in ``where``."""
    where.mkdir(parents=True, exist_ok=True)
    ca = _Authority("dask-test")
    cert, key = ca.issue("dask-node", sans)
    (where / "ca.pem").write_bytes(_pem(ca.cert))
    (where / "node.pem").write_bytes(_pem(cert))
    k = where / "node.key"
    k.write_bytes(_key_pem(key))
    os.chmod(k, 0o600)
    return {"ca": str(where / "ca.pem"), "cert": str(where / "node.pem"), "key": str(k)}


def dask_client_config(files: dict[str, str]) -> dict:
    """``dask.config.set(...)`` for a client that speaks TLS with these files."""
    return {"distributed.comm.tls.ca-file": files["ca"], "distributed.comm.tls.client.cert": files["cert"],
            "distributed.comm.tls.client.key": files["key"], "distributed.comm.require-encryption": True}


def dask_client_env(files: dict[str, str]) -> dict[str, str]:
    """The same as DASK_* environment variables (for a ``zflock`` subprocess)."""
    return {"DASK_DISTRIBUTED__COMM__TLS__CA_FILE": files["ca"],
            "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT": files["cert"],
            "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY": files["key"],
            "DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION": "True"}


def dask_security(files: dict[str, str]):
    from distributed.security import Security

    return Security(tls_ca_file=files["ca"], tls_scheduler_cert=files["cert"], tls_scheduler_key=files["key"],
                    tls_worker_cert=files["cert"], tls_worker_key=files["key"], tls_client_cert=files["cert"],
                    tls_client_key=files["key"], require_encryption=True)
