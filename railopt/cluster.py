"""Batches on a Dask cluster (``--dask local`` or ``--dask tcp://HOST:PORT``).

:func:`dask_pool` gives an object with the ``submit`` of a process pool, whose futures
have ``result()`` and ``cancel()``, so that :func:`railopt.assess.assess` and
:func:`railopt.ingest.ingest` run their batches on it as on their own worker processes.
The known traps, and what is done about them:

- BLAS threads: a local cluster's workers are processes with one thread each and one
  BLAS thread (``OMP_NUM_THREADS`` etc. set to 1 before they start); the workers of an
  existing cluster are the operator's to start so (``dask worker --nthreads 1``; Dask's
  nanny sets the BLAS variables to 1 by default, ``distributed.nanny.pre-spawn-environ``).
- Nested process pools: a batch's analysis runs in its worker's process and starts none
  (Dask's workers are daemon processes, which may not have children).
- Large arrays in the task graph: a batch's signals (about 1.4 MB for 10 runs) are
  scattered to the cluster first and the task names them, instead of carrying them.
- A killed command: its local cluster's workers leave with it (their nanny's connection
  goes; measured: gone within 5 s of a SIGKILL).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager

from .errors import InputError
from .parallel import single_threaded_blas

#: Seconds to wait for an existing cluster's scheduler.
CONNECT_TIMEOUT_S = 20
_SMALL = (str, bytes, int, float, bool, type(None), dict, list, tuple)


class DaskPool:
    """``submit(fn, *args)`` on a ``distributed.Client``; larger arguments scattered."""

    def __init__(self, client):
        self.client = client

    def submit(self, fn, *args):
        args = [
            a if isinstance(a, _SMALL) else self.client.scatter(a, hash=False, direct=False)
            for a in args
        ]
        return self.client.submit(fn, *args, pure=False)


def parse_address(spec: str) -> tuple[str | None, int | None]:
    """``local``, ``local:N`` (N workers) or a scheduler address → (address, workers)."""
    if spec == "local" or spec.startswith("local:"):
        n = spec.partition(":")[2]
        if n and not (n.isdigit() and int(n) >= 1):
            raise InputError(f"--dask {spec}: expected local, local:N (N >= 1) or tcp://HOST:PORT")
        return None, int(n) if n else None
    if "://" not in spec:
        raise InputError(f"--dask {spec}: expected local, local:N or tcp://HOST:PORT")
    return spec, None


@contextmanager
def dask_pool(spec: str) -> Iterator[DaskPool]:
    """A :class:`DaskPool` on a local cluster (``local``: one worker per core,
    ``local:N``) or on the scheduler at ``spec``; closed (the local cluster stopped) on
    exit. An unreachable scheduler is an :class:`InputError`."""
    from distributed import Client, LocalCluster

    address, n = parse_address(spec)
    if address is not None:
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--dask {spec}: cannot reach the scheduler ({exc})") from None
        try:
            yield DaskPool(client)
        finally:
            client.close()
        return
    with (
        single_threaded_blas(),  # inherited by the worker processes
        LocalCluster(
            n_workers=n or os.cpu_count() or 1,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield DaskPool(client)


__all__ = ["DaskPool", "dask_pool", "parse_address"]
