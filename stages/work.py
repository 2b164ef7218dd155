"""How stages spread work over processes: one worker per day, on joblib's local processes (loky) or a Dask
cluster; the options that choose them are checked here before any work."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from ghcli.errors import GhcliError

BACKENDS = ("loky", "dask")


def check_args(jobs: int, backend: str = "loky", address: str | None = None) -> None:
    """``--jobs``, ``--backend`` and ``--address``: refused before any work."""
    if not 1 <= jobs <= 1024:
        raise GhcliError(f"--jobs {jobs}: expected 1 to 1024 worker processes")
    if backend not in BACKENDS:
        raise GhcliError(f"--backend {backend!r}: use loky or dask")
    if backend == "dask" and not address:
        raise GhcliError("--backend dask needs --address tcp://host:port")


@contextmanager
def workers(jobs: int, backend: str = "loky", address: str | None = None) -> Iterator[Any]:
    """A joblib ``Parallel`` yielding results as they finish: ``jobs`` local processes, or every worker of the
    Dask scheduler at ``address``."""
    from joblib import Parallel, parallel_config

    client = None
    if backend == "dask":
        from dask.distributed import Client

        try:
            client = Client(address, timeout="10s")
        except Exception as exc:  # connection errors come in many types
            raise GhcliError(f"--address {address}: cannot reach the Dask scheduler ({exc})") from None
    try:
        with parallel_config(backend=backend, n_jobs=jobs if backend == "loky" else -1):
            yield Parallel(return_as="generator_unordered")
    finally:
        if client is not None:
            client.close()
