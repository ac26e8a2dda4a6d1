"""Where episodes run: local processes (the default) or Ray tasks (``--backend ray``).

``dlotk collect`` and ``dlotk eval`` hand their work to :func:`run_ray` as a list of tasks
(one episode, or one group of evaluation cases, each), and ``dlotk train mbpo`` its
self-curriculum's imagined evaluation (a group of candidate goals a task, with the epoch's
model and policy shared through the object store); each Ray worker writes its episodes
straight into the dataset, exactly as a local worker does, so the dataset folder must be
on a file system every Ray node sees. Results equal a local run's with the same seeds:
every episode draws its randomness from its own seed, whichever process runs it.

A worker that dies mid-task (the process killed, the node lost) loses only that task's
unfinished episodes. They are retried under the **same** ids: Ray reports the death only
once the process is gone, so nothing else can still write those ids, and the dead
writer's ``<id>.mcap.partial`` is removed before the retry (so ``Dataset.check`` stays
clean and the dataset's ids match a local run's). Ray's own retries are off, since a blind
rerun would collide with the dead partial; the retries are reported (:class:`Retry`).

Ray is the optional extra ``dlotk[ray]``, imported only when ``--backend ray`` is used.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from dlotk.errors import DlotkError

BACKENDS = ("local", "ray")
MAX_ATTEMPTS = 3
"""Attempts per task before a worker death fails the run."""


def check_backend(backend: str, address: str | None) -> None:
    """Validate ``--backend`` / ``--address`` (ValueError: a one-line message)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError(f"address={address!r} is only used with backend=ray")


def require_ray() -> Any:
    """The ``ray`` module, or a DlotkError that names the extra to install."""
    try:
        import ray
    except ImportError:
        raise DlotkError("backend=ray needs Ray: pip install 'dlotk[ray]'") from None
    return ray


@dataclass(frozen=True)
class Retry:
    """A task rerun after its worker died.

    Attributes:
        task: The task's index in the submitted list.
        attempt: The attempt that failed (0: the first).
        reason: Ray's one-line account of the death.
    """

    task: int
    attempt: int
    reason: str


def _connect(ray: Any, address: str | None, num_cpus: int) -> bool:
    """Connect to ``address`` (or start a local cluster on loopback); True if this call started Ray."""
    if ray.is_initialized():
        return False
    if address is None:
        # A private local cluster with 127.0.0.1 as its node IP. Ray 2.61's GCS and raylet still
        # listen on every interface of the host (docs/scale-out.md): the tests and
        # bench_scale.py run it in a loopback-only network namespace.
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            log_to_driver=False,
            configure_logging=False,
        )
    else:
        _reachable(address)
        try:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, TimeoutError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DlotkError(
                f"cannot join the Ray cluster at {address!r} ({first}); check the address"
            ) from None
    return True


CONNECT_TIMEOUT_S = 5.0
"""How long :func:`_reachable` waits for a cluster's port before giving up."""


def _reachable(address: str) -> None:
    """Fail fast, in one line, when ``HOST:PORT`` does not accept connections.

    ``ray.init`` retries an unreachable address for minutes, printing warnings, so a typo in
    ``--address`` looked like a hang. ``"auto"`` and addresses without a port are left to Ray.
    """
    import socket

    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise DlotkError(
            f"no Ray cluster answers at {address} ({exc.strerror or exc}); start one with "
            "`ray start --head` there, or check the address"
        ) from None


@contextmanager
def ray_session(backend: str, address: str | None, num_cpus: int) -> Iterator[None]:
    """Hold one Ray connection for a whole run (a no-op for the local backend).

    :func:`run_ray` connects and disconnects around each call unless Ray is already
    connected; a run that calls it once per epoch (the curriculum) connects once here instead
    of starting a local cluster every epoch.
    """
    if backend != "ray":
        yield
        return
    ray = require_ray()
    started = _connect(ray, address, num_cpus)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def run_ray(
    fn: Callable[..., Any],
    tasks: list[tuple[Any, ...]],
    *,
    address: str | None,
    num_cpus: int,
    on_result: Callable[[int, Any], None] | None = None,
    before_retry: Callable[[int], None] | None = None,
    shared: Any = None,
) -> tuple[list[Any], list[Retry]]:
    """Run ``fn(*task)`` for every task as a Ray task (one CPU each); results in task order.

    Args:
        fn: A module-level function (importable on the workers).
        tasks: The argument tuples.
        address: A Ray cluster's address; ``None``: a local cluster of ``num_cpus`` CPUs
            (or the Ray this process is already connected to).
        num_cpus: CPUs of a local cluster.
        on_result: Called in completion order with (task index, result).
        before_retry: Called with the task index after its worker died, before the rerun
            (to clear what the dead worker left); it may replace ``tasks[i]``, which is rerun.
        shared: When not ``None``, put in Ray's object store once and passed to every task
            as its first argument, ``fn(shared, *task)`` (weights every task needs, sent to
            each node once instead of with every task).

    Returns:
        The results and the retries.

    Raises:
        DlotkError: A task's worker died :data:`MAX_ATTEMPTS` times.
    """
    ray = require_ray()
    started = _connect(ray, address, num_cpus)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        head: tuple[Any, ...] = () if shared is None else (ray.put(shared),)
        refs: dict[Any, tuple[int, int]] = {remote.remote(*head, *t): (i, 0) for i, t in enumerate(tasks)}
        results: list[Any] = [None] * len(tasks)
        retries: list[Retry] = []
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            ref = done[0]
            i, attempt = refs.pop(ref)
            try:
                results[i] = ray.get(ref)
            except (
                ray.exceptions.WorkerCrashedError,
                ray.exceptions.NodeDiedError,
                ray.exceptions.LocalRayletDiedError,
            ) as exc:
                reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                if attempt + 1 >= MAX_ATTEMPTS:
                    raise DlotkError(
                        f"task {i}: its Ray worker died {MAX_ATTEMPTS} times ({reason})"
                    ) from None
                retries.append(Retry(i, attempt, reason))
                if before_retry is not None:
                    before_retry(i)
                refs[remote.remote(*head, *tasks[i])] = (i, attempt + 1)
                continue
            except ray.exceptions.RayTaskError as exc:  # the task's own exception, as a local run raises it
                cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                raise cause from None
            if on_result is not None:
                on_result(i, results[i])
        return results, retries
    finally:
        if started:
            ray.shutdown()


def remove_partials(dataset: Any, ids: Sequence[str | None]) -> None:
    """Remove the ``.partial`` files a dead worker left for ``ids`` (published episodes stay)."""
    # MCAP and protobuf, which the run configs that import this module do not need.
    from dlotk.logs.writer import PARTIAL_SUFFIX

    for eid in ids:
        if eid is None:
            continue
        path = dataset.episode_path(eid)
        path.with_name(path.name + PARTIAL_SUFFIX).unlink(missing_ok=True)
