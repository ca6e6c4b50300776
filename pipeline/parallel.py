"""Independent work items (episodes, folds, evaluation trials, rollouts) on Ray tasks, or serially.

Why Ray and not `multiprocessing` or `concurrent.futures`: the same call runs on this machine's cores and, with
`--ray-address` (or `RAY_ADDRESS`), on a running cluster, and Ray retries a task whose worker died (killed, out
of memory, a lost node) without flexid writing a scheduler. What flexid adds is small and is the contract its
stages rely on:

- **Results do not depend on the number of workers.** Items return in their input order, each item carries
  its own seed (the caller derives it from the item's identity, never from a shared generator), and every item
  runs with one BLAS/torch thread whether it runs serially or in a worker (a reduction split over a different
  number of threads rounds differently). `--workers 1` runs in this process, without Ray.
- **A failure is the item's failure, told once.** A `FlexidError` raised inside a task (bad input, a bad
  parameter) reaches the caller as the same exception with the same message it has serially, the other tasks
  are cancelled, and the stage exits with it: nothing hangs and nothing is retried (bad input stays bad). A
  worker that *dies* (a system failure) is retried up to `retries` times by Ray itself; after that the stage
  fails naming the item.
- **At most `count` items in flight**, so `--workers 2` on a cluster of 64 CPUs uses two, and one local Ray
  instance serves any worker count.

Ray starts on first use (about 3 s here, see `reports/bench/scale.json`); the process's exit stops it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

from pipeline.errors import FlexidError

log = logging.getLogger("flexid.parallel")

Item = TypeVar("Item")
Result = TypeVar("Result")

WORKERS_ENV = "FLEXID_WORKERS"
ADDRESS_ENV = "RAY_ADDRESS"
NICENESS_ENV = "RAY_worker_niceness"  # read by the raylet when it starts: how much nicer its workers run
RAY_DEFAULT_NICENESS = "15"
# the local object store: enough for a few episodes' arrays in flight, far below Ray's 30 % of RAM default
LOCAL_OBJECT_STORE_BYTES = 512 * 1024**2
PACKAGE_DIR = Path(__file__).resolve().parent


class WorkerError(FlexidError):
    """A work item's worker died more often than it may be retried, or the cluster cannot run the work."""


@dataclass(frozen=True)
class Workers:
    """How a stage runs its independent items: `count` in flight at once (1: serially, in this process),
    on the local machine or on the Ray cluster at `address`; a dead worker's task is retried `retries` times."""

    count: int = 1
    address: str | None = None
    retries: int = 2

    def __post_init__(self) -> None:
        if self.count < 1:
            raise FlexidError(f"--workers {self.count}: must be at least 1")
        if self.retries < 0:
            raise FlexidError(f"retries {self.retries}: must be at least 0")

    @property
    def serial(self) -> bool:
        return self.count == 1 and self.address is None

    def describe(self) -> str:
        if self.serial:
            return "serially in this process (--workers 1)"
        where = f"the Ray cluster at {self.address}" if self.address else "a local Ray instance"
        return f"{self.count} worker(s) on {where}"


SERIAL = Workers()


def resolve(workers: int | None = None, address: str | None = None, retries: int = 2) -> Workers:
    """The CLI's `--workers` and `--ray-address`, falling back on FLEXID_WORKERS and RAY_ADDRESS. Without
    either, every core of this machine (`os.sched_getaffinity`, which honours a container's CPU set); with a
    cluster address and no count, the cluster's CPUs."""
    if workers is None and os.environ.get(WORKERS_ENV):
        raw = os.environ[WORKERS_ENV]
        try:
            workers = int(raw)
        except ValueError:
            raise FlexidError(f"{WORKERS_ENV}={raw!r}: not a whole number of workers") from None
    address = cluster_address(address)
    if workers is None:
        workers = _cluster_cpus(address) if address else len(os.sched_getaffinity(0))
    return Workers(count=workers, address=address, retries=retries)


def cluster_address(address: str | None = None) -> str | None:
    """`--ray-address`, else $RAY_ADDRESS, else None (a local instance)."""
    return address or os.environ.get(ADDRESS_ENV) or None


def _cluster_cpus(address: str) -> int:
    _init(address)
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 0)))


def connect(address: str) -> None:
    """Join the Ray cluster at `address` (HOST:PORT of its head), shipping this checkout's package to it."""
    _init(address)


def start_local(num_cpus: int | None = None) -> None:
    """Start Ray on this machine with `num_cpus` CPUs (default: every usable core), unless it runs already."""
    _init(None, num_cpus)


def _init(address: str | None, num_cpus: int | None = None) -> None:
    import ray

    if ray.is_initialized():
        return
    started = time.perf_counter()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network at run time: no usage report either
    # Ray starts workers 15 niceness levels below the driver: on a busy machine they would lose to any other
    # process, and a stage on Ray would run slower than serially (reports/bench/scale.json, workers section)
    os.environ.setdefault(NICENESS_ENV, "0")
    # the driver's environment, so that workers read the same offline settings and find the same HF cache
    env_vars = {
        k: os.environ[k]
        for k in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE", "HF_HOME", "MPLBACKEND", "PYTHONHASHSEED")
        if k in os.environ
    }
    if address and address != "auto":
        _check_reachable(address)
    try:
        if address:
            # ship this checkout's package, so the cluster runs the code that the driver runs
            runtime_env = {"env_vars": env_vars, "py_modules": [str(PACKAGE_DIR)]}
            ray.init(
                address=address, runtime_env=runtime_env, logging_level=logging.WARNING, namespace="flexid"
            )
        else:
            os.environ.pop(ADDRESS_ENV, None)  # ray.init() would read it and join that cluster instead
            ray.init(
                address="local",  # a new instance: never join a `ray start` cluster found in /tmp/ray
                num_cpus=num_cpus or len(os.sched_getaffinity(0)),
                object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                include_dashboard=False,
                # the driver's own checkout first on the workers' path: the code that runs is the code that called
                runtime_env={"env_vars": {**env_vars, "PYTHONPATH": _pythonpath()}},
                logging_level=logging.WARNING,
                namespace="flexid",
            )
    except Exception as error:  # ConnectionError, a version mismatch, a head that is not there
        where = address or "this machine"
        raise WorkerError(f"Ray could not start on {where}: {type(error).__name__}: {error}") from None
    if not address:
        _reap_with_driver()
    if threading.current_thread() is threading.main_thread():
        # ray.init installs its own SIGTERM handler (it exits -6 mid-write): flexid's unwinds like Ctrl-C, so
        # the temporary outputs are removed and the CLI shuts Ray down with the driver
        from pipeline.fsutil import interrupt_on_sigterm

        interrupt_on_sigterm()
    if not ray.cluster_resources().get("CPU"):
        raise WorkerError(f"the Ray cluster at {address} has no CPUs to run tasks on")
    log.info("Ray started in %.1f s: %s", time.perf_counter() - started, ray.cluster_resources().get("CPU"))


# Run by a small process beside the local Ray instance: it blocks on a pipe that only the driver holds open,
# so EOF means the driver has gone, however it went (SIGKILL included). Ray fate-shares the processes it starts
# itself with the driver, but not those raylet starts (ray::DashboardAgent, ray::RuntimeEnvAgent, whose command
# lines are rewritten), which SIGKILL leaves orphaned (measured here: both, every time); so the reaper notes the
# driver's descendants every half second while it lives, and kills those that are still there when it dies.
_REAPER = """
import os, select, sys, psutil
driver = psutil.Process(int(sys.argv[1]))
seen = {}
while True:
    try:
        for child in driver.children(recursive=True):
            if child.pid != os.getpid():
                seen[child.pid] = child
    except psutil.NoSuchProcess:
        pass
    ready, _, _ = select.select([sys.stdin], [], [], 0.5)
    if ready and not sys.stdin.buffer.read1(1):
        break
for child in seen.values():
    try:
        if child.is_running():  # the same process (psutil compares its start time), not a reused pid
            child.kill()
    except psutil.Error:
        pass
"""
_reaper_pipe: int | None = None


def _reap_with_driver() -> None:
    """Start the reaper of this process's local Ray session (see _REAPER); the pipe's write end stays open in
    this process (not inherited by its children) until it exits."""
    global _reaper_pipe
    import subprocess

    read_end, write_end = os.pipe()
    subprocess.Popen(
        [sys.executable, "-c", _REAPER, str(os.getpid())],
        stdin=read_end,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # not in the driver's process group: a Ctrl-C there does not reach it
    )
    os.close(read_end)
    _reaper_pipe = write_end


def _pythonpath() -> str:
    rest = os.environ.get("PYTHONPATH")
    return os.pathsep.join([str(PACKAGE_DIR.parent), *([rest] if rest else [])])


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Fail fast on a head that is not there: Ray itself keeps retrying the connection for a minute or more."""
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise WorkerError(
            f"--ray-address {address!r}: expected HOST:PORT (the head's GCS, e.g. 10.0.0.5:6379)"
        )
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as error:
        raise WorkerError(
            f"Ray could not start on {address}: nothing answers there ({error}); is `ray start --head` running, "
            "and is the port open from this machine?"
        ) from None


@contextmanager
def one_thread():
    """One BLAS/torch thread for the item: serially as in a Ray worker (which Ray starts with
    OMP_NUM_THREADS=1), so that a reduction rounds the same whatever the number of workers."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if torch is not None and before is not None:
            torch.set_num_threads(before)


def _run_item(fn: Callable[[Any], Any], item: Any) -> Any:
    import torch  # noqa: F401  (so one_thread() can set it; every worker's numeric code imports it anyway)

    with one_thread():
        return fn(item)


def map_items(
    fn: Callable[[Item], Result],
    items: Sequence[Item],
    workers: Workers = SERIAL,
    desc: str = "items",
    names: Sequence[str] | None = None,
    unit: str = "item",
) -> list[Result]:
    """`[fn(item) for item in items]`, in order, on `workers`. `fn` and the items must pickle (a module-level
    function, or a functools.partial of one); `names` label the items in errors and progress."""
    return list(iter_items(fn, items, workers, desc, names, unit))


def iter_items(
    fn: Callable[[Item], Result],
    items: Sequence[Item],
    workers: Workers = SERIAL,
    desc: str = "items",
    names: Sequence[str] | None = None,
    unit: str = "item",
    lookahead: int | None = None,
) -> Iterator[Result]:
    """`fn(item)` for each item, yielded in input order as soon as it and every item before it are done, with
    `workers.count` tasks in flight. At most `lookahead` results (default twice the count) are held by the
    driver at once, waiting for an earlier one, so a stage that writes each result as it comes holds a bounded
    number of them, however many items there are, and no worker idles waiting for a batch's slowest item."""
    items = list(items)
    names = [str(n) for n in names] if names is not None else [f"{desc} {i}" for i in range(len(items))]
    if len(names) != len(items):
        raise ValueError(f"{len(names)} names for {len(items)} items")
    if workers.serial or (len(items) <= 1 and workers.address is None):
        for item in tqdm(items, desc=desc, unit=unit, leave=False):
            yield _run_item(fn, item)
        return
    yield from _iter_ray(fn, items, workers, desc, names, unit, lookahead or 2 * workers.count)


def _iter_ray(fn, items: list, workers: Workers, desc: str, names: list[str], unit: str, lookahead: int):
    _init(workers.address)
    import ray
    from ray.exceptions import RayTaskError

    remote = ray.remote(num_cpus=1, max_retries=workers.retries, retry_exceptions=False)(_run_item)
    fn_ref = ray.put(fn)
    pending: dict = {}  # ref → index, in flight
    done: dict[int, Any] = {}  # index → result, finished but not yet yielded
    next_submit = next_yield = 0
    log.info("%s: %d %s(s) on %s", desc, len(items), unit, workers.describe())
    with tqdm(total=len(items), desc=desc, unit=unit, leave=False) as bar:
        try:
            while next_yield < len(items):
                while (
                    next_submit < len(items)
                    and len(pending) < workers.count
                    and next_submit - next_yield < max(lookahead, workers.count)
                ):
                    pending[remote.remote(fn_ref, items[next_submit])] = next_submit
                    next_submit += 1
                finished, _ = ray.wait(list(pending), num_returns=1)
                for ref in finished:
                    index = pending.pop(ref)
                    try:
                        done[index] = ray.get(ref)
                    except RayTaskError as error:
                        cause = error.cause if isinstance(error.cause, BaseException) else None
                        if isinstance(cause, FlexidError | ValueError | KeyError | FileNotFoundError):
                            raise cause from None  # the same error, with the same message, as serially
                        raise WorkerError(f"{names[index]}: failed in a Ray worker: {error}") from None
                    except ray.exceptions.RayError as error:  # the worker died more often than retried
                        raise WorkerError(
                            f"{names[index]}: its worker died {workers.retries + 1} time(s) (killed or out of "
                            f"memory?): {type(error).__name__}: {error}"
                        ) from None
                    bar.update(1)
                while next_yield in done:
                    yield done.pop(next_yield)
                    next_yield += 1
        finally:  # an error, or a caller that stopped early (GeneratorExit): nothing is left running
            for ref in pending:
                ray.cancel(ref, force=True)
            for ref in pending:  # collect them, so Ray does not report their errors as unhandled later
                with contextlib.suppress(Exception):  # cancelled, or failed too: the first error is told
                    ray.get(ref, timeout=10)
