"""Where a study's flights run: the local process pool, or Dask (``wary eval --backend``).

Every flight of a study is a pure function of its job (settings, scenario, walk or trial seed,
method), so where it runs changes nothing but its wall times.  Two backends run the jobs and hand
each result back as it finishes (``on_done(index, result)``, in the order they finish; the caller
keeps job order, ``tools.study.run_jobs``):

* ``local`` (the default): a ``concurrent.futures.ProcessPoolExecutor`` of ``workers`` processes
  (all cores by default), or this process alone with ``workers = 1``;
* ``dask``: Dask tasks on a ``distributed.LocalCluster`` of ``workers`` single-threaded worker
  processes on 127.0.0.1, or on a running cluster given by ``scheduler`` (``tcp://HOST:PORT``).
  It needs the optional extra ``wary[cluster]``.

Without a shared file system: each Dask task carries the bytes of the local files its job reads
(a ``--walks`` file and the paper study's ``*_metrics.txt`` beside it, a ``--crossings`` scene
file, a scenario TOML; scattered once per distinct set and sent to each worker once), which the
worker writes to its own temporary directory under the same names; and the SHA-256 of this
machine's calibration artifact and vehicle file, which the worker compares with its own
installed ones before it flies (a worker with another artifact refuses the task: its flights
would not be this study's).  Numba kernels compile on each worker's first
flight (``run_one`` warms them up before its loop, a few seconds; later flights on that worker
reuse them).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import re
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import InputError

log = logging.getLogger(__name__)

BACKENDS = ("local", "dask")
CONNECT_TIMEOUT_S = 5.0  # how long a --scheduler has to answer
_SCHEDULER_RE = re.compile(r"^tcp://[A-Za-z0-9_.\-\[\]:]+:\d{1,5}$")

OnDone = Callable[[int, Any], None]


@dataclass(frozen=True)
class Backend:
    """``kind`` (local or dask), ``workers`` (None: all cores), ``scheduler`` (dask only)."""

    kind: str = "local"
    workers: int | None = None
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in BACKENDS:
            raise InputError(f"--backend {self.kind!r}: one of {', '.join(BACKENDS)}")
        if self.workers is not None and (isinstance(self.workers, bool) or self.workers < 1):
            raise InputError(f"--workers must be at least 1, got {self.workers}")
        if self.scheduler is not None:
            if self.kind != "dask":
                raise InputError("--scheduler is for --backend dask")
            if not _SCHEDULER_RE.match(self.scheduler):
                raise InputError(f"--scheduler {self.scheduler!r}: expected tcp://HOST:PORT")

    @property
    def n_workers(self) -> int:
        return self.workers or os.cpu_count() or 1


def run(
    backend: Backend, fn: Callable[[Any], Any], jobs: Sequence[tuple[int, Any]], on_done: OnDone
) -> None:
    """Fly every ``(index, job)`` with ``fn`` on ``backend``, calling ``on_done`` per result."""
    if not jobs:
        return
    if backend.kind == "dask":
        _run_dask(backend, fn, jobs, on_done)
    elif backend.n_workers == 1:
        for i, job in jobs:
            on_done(i, fn(job))
    else:
        with ProcessPoolExecutor(max_workers=backend.n_workers) as pool:
            futures = {pool.submit(fn, job): i for i, job in jobs}
            try:
                for fut in as_completed(futures):
                    on_done(futures[fut], fut.result())
            except BaseException:  # Ctrl-C, a failed flight: start no more of them
                pool.shutdown(wait=False, cancel_futures=True)
                raise


# ------------------------------------------------------------------------------------ dask


def import_distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise InputError(
            "--backend dask needs Dask: pip install 'wary[cluster]' (dask[distributed])"
        ) from None
    return distributed


def _client(backend: Backend) -> tuple[Any, Any]:
    """A connected ``distributed.Client`` and the ``LocalCluster`` it owns (or None)."""
    distributed = import_distributed()
    logging.getLogger("distributed").setLevel(logging.WARNING)  # its INFO lines are not ours
    if backend.scheduler is not None:
        try:
            client = distributed.Client(backend.scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
        except (OSError, TimeoutError) as exc:
            raise InputError(
                f"--scheduler {backend.scheduler}: no Dask scheduler answered within "
                f"{CONNECT_TIMEOUT_S:g} s ({type(exc).__name__})"
            ) from None
        return client, None
    cluster = distributed.LocalCluster(
        n_workers=backend.n_workers, threads_per_worker=1, processes=True,
        host="127.0.0.1", dashboard_address="127.0.0.1:0", silence_logs=logging.WARNING,
    )  # fmt: skip
    return distributed.Client(cluster), cluster


def _run_dask(
    backend: Backend, fn: Callable[[Any], Any], jobs: Sequence[tuple[int, Any]], on_done: OnDone
) -> None:
    distributed = import_distributed()
    client, cluster = _client(backend)
    try:
        digests = install_digests()
        shipped: dict[tuple[str, ...], Any] = {}  # each distinct set of files sent once
        futures = {}
        for i, job in jobs:
            names = _file_values(job)
            if names not in shipped:
                files = job_files(job)
                shipped[names] = client.scatter([files], hash=False)[0] if files else {}
            fut = client.submit(remote_call, fn, job, shipped[names], digests, pure=False)
            futures[fut] = i
        for fut in distributed.as_completed(futures):
            on_done(futures[fut], fut.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ------------------------------------------------------------ what a task carries to its worker

_FILE_FIELDS = ("walk_spec", "path", "scenario")  # tools.study.Job, tools.crossing.CrossingJob


def _local_files(value: str) -> list[Path]:
    """The files a job field names on this machine: the file, and a paper study run's
    ``*_metrics.txt`` beside its ``*_positions.pkl`` (``tools.study.paper_drone``)."""
    p = Path(value)
    try:
        if value.startswith("generate:") or not p.is_file():
            return []
    except OSError:
        return []
    out = [p]
    if p.name.endswith("_positions.pkl"):
        m = p.with_name(p.name.replace("_positions.pkl", "_metrics.txt"))
        if m.is_file():
            out.append(m)
    return out


def _file_values(job: Any) -> tuple[str, ...]:
    """The values of the job's fields that may name a local file (the key of what it ships)."""
    return tuple(str(getattr(job, name, "")) for name in _FILE_FIELDS)


def job_files(job: Any) -> dict[str, dict[str, bytes]]:
    """Per file field of ``job``, the bytes of the local files it names (name -> bytes)."""
    files: dict[str, dict[str, bytes]] = {}
    if dataclasses.is_dataclass(job) and not isinstance(job, type):
        for name in _FILE_FIELDS:
            value = getattr(job, name, None)
            if isinstance(value, str):
                found = _local_files(value)
                if found:
                    files[name] = {p.name: p.read_bytes() for p in found}
    return files


def materialise(job: Any, files: dict[str, dict[str, bytes]]) -> Any:
    """On the worker: the shipped files written under their names in a directory of their
    own (named by their digest), and ``job`` pointed at them."""
    changes: dict[str, str] = {}
    for name, by_name in files.items():
        h = hashlib.sha256()
        for fname in sorted(by_name):
            h.update(fname.encode() + b"\0" + by_name[fname])
        d = Path(tempfile.gettempdir()) / "wary-dask-files" / h.hexdigest()[:24]
        d.mkdir(parents=True, exist_ok=True)
        for fname, data in by_name.items():
            target = d / fname
            if not target.is_file() or target.read_bytes() != data:
                tmp = d / f".{fname}.{os.getpid()}"
                tmp.write_bytes(data)
                tmp.replace(target)
        changes[name] = str(d / Path(getattr(job, name)).name)
    return dataclasses.replace(job, **changes) if changes else job


def install_digests() -> dict[str, str]:
    """SHA-256 of the installed calibration artifact and vehicle file every flight loads."""
    from calibration.artifact import SHIPPED_PATH
    from calibration.vehicle import BUILTIN_DIR
    from sitl.factory import DEFAULT_VEHICLE

    paths = {"calibration artifact": SHIPPED_PATH,
             "vehicle file": BUILTIN_DIR / f"{DEFAULT_VEHICLE}.toml"}  # fmt: skip
    return {what: hashlib.sha256(p.read_bytes()).hexdigest() for what, p in paths.items()}


def remote_call(
    fn: Callable[[Any], Any],
    job: Any,
    files: dict[str, dict[str, bytes]],
    digests: dict[str, str],
) -> Any:
    """One Dask task: check the worker's installed artifact, write the job's files, fly it."""
    mine = install_digests()
    for what, digest in digests.items():
        if mine.get(what) != digest:
            raise InputError(
                f"this Dask worker's {what} (sha256 {mine.get(what, '?')[:12]}) is not the "
                f"client's ({digest[:12]}): install the same wary on every worker"
            )
    return fn(materialise(job, files))
