"""Where `generate` runs its shards: the local process pool (synthtraj.samples) or a Ray cluster.

The Ray engine submits one task per shard; each task calls `samples.write_shard_task`, the same per-shard
function the local pool runs, so both engines write the same bytes for the same seed. Tasks write their shard
atomically (`*.tmp`, then rename) straight into the output directory, which must be a path every node sees
(NFS, a mounted bucket); the driver only collects the manifest entries and writes the manifest. A task whose
worker dies (killed, out of memory, node lost) is resubmitted up to `max_retries` times. Ray is imported
lazily: `pip install synthtraj` stays light and only `--engine ray` needs `synthtraj[ray]`.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from synthtraj.errors import SynthtrajError

ENGINES = ("local", "ray")
RAY_MISSING = "--engine ray needs Ray: pip install 'synthtraj[ray]'"
CONNECT_TIMEOUT = 5.0  # seconds to reach --address HOST:PORT


def import_ray():
    """The `ray` module, or SynthtrajError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise SynthtrajError(RAY_MISSING) from None
    return ray


@dataclass
class RayEngine:
    """Runs `task(args, shard)` as one Ray task per shard and yields their manifest entries as they finish.

    address: None starts a local Ray on this machine (`num_cpus` cores, default all), "auto" joins the
    cluster this machine belongs to, "HOST:PORT" a remote one. If Ray is already initialised in this process
    (a test, a notebook) that session is used and left running; a session the engine started is shut down.
    """

    address: str | None = None
    num_cpus: int | None = None  # only for a local Ray started here
    max_retries: int = 3  # resubmissions of a task whose worker died
    task: Callable[[tuple, int], dict] | None = None  # default samples.write_shard_task (tests inject faults)

    def connect(self) -> None:
        """Start or reach Ray now (before the output folder is touched); `__call__` then uses the session
        and `close` shuts it down if this call started it."""
        self._started = self._connect(import_ray())

    def close(self) -> None:
        ray = import_ray()
        if getattr(self, "_started", False) and ray.is_initialized():
            ray.shutdown()
        self._started = False

    def __call__(self, args: tuple, shards: list[int]) -> Iterator[dict]:
        ray = import_ray()
        started = self._connect(ray)
        from synthtraj.samples import write_shard_task

        remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(self.task or write_shard_task)
        pending: dict = {}
        try:
            args_ref = ray.put(args)  # the chain and config travel once per node, not once per task
            pending = {remote.remote(args_ref, k): k for k in shards}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    shard = pending.pop(ref)
                    yield self._result(ray, ref, shard)
        finally:
            for ref in pending:  # interrupted: stop the rest so no task writes into the directory later
                ray.cancel(ref, force=True)
            if pending:
                ray.wait(list(pending), num_returns=len(pending), timeout=30)
            if started:
                ray.shutdown()

    def _connect(self, ray) -> bool:
        """Initialise Ray unless it already is; True if this call started the session. A HOST:PORT that
        accepts no TCP connection within CONNECT_TIMEOUT seconds fails at once (Ray itself retries for
        minutes)."""
        if ray.is_initialized():
            return False
        if self.address not in (None, "auto"):
            host, _, port = self.address.removeprefix("ray://").rpartition(":")
            try:
                socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT).close()
            except OSError as e:
                reason = e.strerror or str(e) or type(e).__name__
                raise SynthtrajError(f"--address {self.address}: cannot reach Ray ({reason})") from None
        kwargs = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": True}
        try:
            if self.address is None:
                ray.init(num_cpus=self.num_cpus, **kwargs)
            else:
                ray.init(address=self.address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = f"--address {self.address}" if self.address else "--engine ray"
            raise SynthtrajError(f"{where}: cannot start or reach Ray ({str(e).splitlines()[0]})") from None
        return True

    def _result(self, ray, ref, shard: int) -> dict:
        """The task's manifest entry; a failure as one SynthtrajError naming the shard."""
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:  # the task raised: deterministic, so not retried
            cause = e.cause if isinstance(e.cause, BaseException) else e
            if isinstance(cause, SynthtrajError):
                raise SynthtrajError(str(cause)) from None
            raise SynthtrajError(f"shard {shard}: Ray task failed ({type(cause).__name__}: {cause})") from None
        except ray.exceptions.RayError as e:  # the worker or its node died more often than max_retries
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise SynthtrajError(f"shard {shard}: its Ray worker died on all {self.max_retries + 1} attempt(s) "
                                 f"({first})") from None


def parse_address(value: str | None) -> str | None:
    """--address: None, "auto" or "HOST:PORT" (also ray://HOST:PORT); SynthtrajError otherwise."""
    if value is None or value == "auto":
        return value
    host, _, port = value.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SynthtrajError(f"--address must be 'auto' or HOST:PORT, got {value!r}")
    return value


def check(engine: str, address: str | None) -> str | None:
    """Validate --engine / --address before anything runs or is written; returns the parsed address."""
    if engine not in ENGINES:
        raise SynthtrajError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "local":
        if address is not None:
            raise SynthtrajError("--address needs --engine ray")
        return None
    import_ray()
    return parse_address(address)


def generate(out: str | os.PathLike, n: int, config, chain, seed: int = 0, shard_size: int = 1000,
             workers: int | None = None, resume: bool = False, overwrite: bool = False, on_shard=None,
             engine: str = "local", address: str | None = None, max_retries: int = 3) -> dict:
    """`samples.generate_dataset` on the chosen engine; returns the manifest. The output, resume and
    overwrite rules are the local engine's, and so are the bytes. With `engine="ray"`, `workers` is the
    CPU count of a local Ray started here (ignored when joining a cluster with `address`)."""
    from synthtraj.samples import generate_dataset, remove_output
    from synthtraj.shards import PLAN

    address = check(engine, address)  # fails before anything is written
    if workers is not None and workers < 1:
        raise SynthtrajError(f"--workers must be >= 1, got {workers}")
    ray_engine = None
    if engine == "ray":
        ray_engine = RayEngine(address=address, num_cpus=workers, max_retries=max_retries)
        ray_engine.connect()  # a Ray that cannot be reached fails before the output folder is touched
        # absolute: Ray workers on other nodes (or in other working directories) write to the same path
        out, workers = Path(out).absolute(), None
    created, had_plan = not Path(out).exists(), (Path(out) / PLAN).exists()
    try:
        return generate_dataset(out, n, config, chain, seed=seed, shard_size=shard_size, workers=workers,
                                resume=resume, overwrite=overwrite, on_shard=on_shard, engine=ray_engine)
    except Exception:
        d = Path(out)
        if not (resume or had_plan) and (d / PLAN).exists() and not any(d.glob("shard-*.mcap")):
            remove_output(d, created)  # failed before its first shard: nothing to resume, nothing left
        raise
    finally:
        if ray_engine is not None:
            ray_engine.close()
