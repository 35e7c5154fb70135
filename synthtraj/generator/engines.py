"""How `generate` runs: the output folder's lock and plan, resume, and the engine that writes the shards (a
local process pool or a Ray cluster).

`generate_dataset` locks the output folder, checks it, records the plan, then has every shard not yet
finished written by one task each, `write_shard_task`; the Ray engine submits that same function, so both
engines write the same bytes for the same seed. Each finished shard's manifest entry (with the sha256 of the
bytes written) goes into the run's journal as it lands; `--resume` keeps a shard only if its file still has
exactly those bytes, so a resumed run is byte-identical to an uninterrupted one.

Tasks write their shard atomically (files.atomic_write) straight into the output directory, which must be a
path every node sees (NFS, a mounted bucket); the driver only collects the manifest entries and writes the
manifest. A task whose worker dies (killed, out of memory, node lost) is resubmitted up to `max_retries`
times. Ray is imported lazily: `pip install synthtraj` stays light and only `--engine ray` needs
`synthtraj[ray]`.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from synthtraj.errors import ShardError, SynthtrajError
from synthtraj.limits import MAX_WORKERS, SEED_MAX
from synthtraj.settings import check as check_settings
from synthtraj.settings import setting

ENGINES = ("local", "ray")
RAY_MISSING = "--engine ray needs Ray: pip install 'synthtraj[ray]'"
CONNECT_TIMEOUT = 5.0  # seconds to reach address HOST:PORT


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
    task: Callable[[tuple, int], dict] | None = None  # default write_shard_task (tests inject faults)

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
                raise SynthtrajError(f"address {self.address}: cannot reach Ray ({reason})") from None
        kwargs = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": True}
        try:
            if self.address is None:
                ray.init(num_cpus=self.num_cpus, **kwargs)
            else:
                ray.init(address=self.address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = f"address {self.address}" if self.address else "--engine ray"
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
            raise SynthtrajError(f"shard {shard}: Ray task failed "
                                 f"({type(cause).__name__}: {cause})") from None
        except ray.exceptions.RayError as e:  # the worker or its node died more often than max_retries
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise SynthtrajError(f"shard {shard}: its Ray worker died on all {self.max_retries + 1} "
                                 f"attempt(s) ({first})") from None


def parse_address(value: str | None) -> str | None:
    """address: None, "auto" or "HOST:PORT" (also ray://HOST:PORT); SynthtrajError otherwise."""
    if value is None or value == "auto":
        return value
    host, _, port = value.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SynthtrajError(f"address must be 'auto' or HOST:PORT, got {value!r}")
    return value


def check(engine: str, address: str | None) -> str | None:
    """Validate --engine and address before anything runs or is written; returns the parsed address."""
    if engine not in ENGINES:
        raise SynthtrajError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "local":
        if address is not None:
            raise SynthtrajError("address (RAY_ADDRESS or [run] address in --config) needs --engine ray")
        return None
    import_ray()
    return parse_address(address)


MAX_SHARDS = 1_000_000  # shard-NNNNNN.mcap: six digits
MAX_SAMPLES = 1 << 63  # sample indices are MCAP log times (uint64) and protobuf uint64s


def generate(out: str | os.PathLike, n: int, config, chain, seed: int = 0, shard_size: int = 1000,
             workers: int | None = None, resume: bool = False, overwrite: bool = False, on_shard=None,
             engine: str = "local", address: str | None = None, max_retries: int = 3) -> dict:
    """`generate_dataset` on the chosen engine; returns the manifest. The output, resume and overwrite rules
    are the same for both engines, and so are the bytes. With `engine="ray"`, `workers` is the CPU count of a
    local Ray started here (ignored when joining a cluster with `address`)."""
    address = check(engine, address)  # fails before anything is written
    if workers is not None and workers < 1:
        raise SynthtrajError(f"--workers must be >= 1, got {workers}")
    if engine == "local":
        return generate_dataset(out, n, config, chain, seed=seed, shard_size=shard_size, workers=workers,
                                resume=resume, overwrite=overwrite, on_shard=on_shard)
    ray_engine = RayEngine(address=address, num_cpus=workers, max_retries=max_retries)
    ray_engine.connect()  # a Ray that cannot be reached fails before the output folder is touched
    try:
        # absolute: Ray workers on other nodes (or in other working directories) write to the same path
        return generate_dataset(Path(out).absolute(), n, config, chain, seed=seed, shard_size=shard_size,
                                resume=resume, overwrite=overwrite, on_shard=on_shard, engine=ray_engine)
    finally:
        ray_engine.close()


# ------------------------------------------------------------------------------------------------ shard tasks
_WORKER: dict = {}


def _init_worker(config, chain, seed: int, out: str, metadata: dict, n: int, shard_size: int) -> None:
    _WORKER.update(config=config, chain=chain, seed=seed, out=out, metadata=metadata, n=n,
                   shard_size=shard_size)


def _init_pool_worker(*args) -> None:
    """`_init_worker` in a pool process that ends with its parent: SIGKILL when the parent dies (Linux
    PR_SET_PDEATHSIG), so after a `kill -9` of `generate` no orphan prints BrokenPipeError tracebacks; Ctrl-C
    is left to the parent, which stops the pool."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: orphans end at their next write instead
        pass
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # the parent died before prctl took effect
        os._exit(0)
    _init_worker(*args)


def _write_one(shard: int) -> dict:
    """Generate and write one shard (a pool task); returns its manifest entry."""
    from synthtraj.generator.samples import generate_samples
    from synthtraj.store.shards import write_shard

    w = _WORKER
    lo, hi = shard * w["shard_size"], min(w["n"], (shard + 1) * w["shard_size"])
    samples = generate_samples(w["config"], w["chain"], w["seed"], lo, hi)
    return write_shard(w["out"], shard, samples, w["metadata"])


def write_shard_task(args: tuple, shard: int) -> dict:
    """One shard from the pool's arguments in a single call (what a Ray task runs): the same bytes as
    the local pool's task."""
    _init_worker(*args)
    return _write_one(shard)


def run_metadata(config, chain, seed: int, n: int, shard_size: int) -> dict:
    """What a synthetic run is a function of: recorded in every shard and in the manifest."""
    from synthtraj import __version__

    return {"source": "synthetic", "generator_config": config.to_dict(), "chain_sha256": chain.sha256,
            "seed": seed, "n": n, "shard_size": shard_size, "synthtraj_version": __version__}


@dataclass
class RunConfig:
    """A generate run besides its samples' recipe (GeneratorConfig): how many, which seed, how stored, where
    run. Each setting with its default, range and help (synthtraj.settings)."""

    n: int = setting(16000, "Samples (paper: about 16k).", range=f"[1, {MAX_SAMPLES}]")
    seed: int = setting(0, "Run seed: sample i depends only on (seed, i).", range=f"[0, {SEED_MAX}]")
    shard_size: int = setting(1000, "Samples per shard file.", range=f"[1, {MAX_SAMPLES}]")
    workers: int | None = setting(None, "Processes (default auto: the CPUs this process may use); any number "
                                  "gives the same bytes.", type=int, range=f"[1, {MAX_WORKERS}]")
    engine: str = setting("local", "local: a process pool here; ray: one Ray task per shard (pip install "
                          "'synthtraj[ray]'), the same bytes; Ray nodes must all see OUTPUT.",
                          choices=("local", "ray"))
    address: str | None = setting(None, "engine ray: 'auto' (this machine's cluster) or HOST:PORT (default: "
                                  "$RAY_ADDRESS; none: start a local Ray with `workers` CPUs).", type=str)
    chain: str | None = setting(
        None, "Chain file from fit-chain (default: the embedded KITTI chain); an order-1 chain gives the "
        "paper's single-state ablation.", type=str)

    def validate(self) -> int:
        """Raise SynthtrajError naming the setting for a bad value; returns the shard count."""
        check_settings(self, SynthtrajError, RUN_FLAGS)
        shards = -(-self.n // self.shard_size)
        if shards > MAX_SHARDS:
            raise SynthtrajError(f"--n {self.n} with --shard-size {self.shard_size} makes {shards} shard "
                                 f"files; at most {MAX_SHARDS:,} (raise --shard-size to at least "
                                 f"{-(-self.n // MAX_SHARDS)})")
        return shards


RUN_FLAGS = ("n", "chain", "seed", "workers", "shard_size", "engine")  # RunConfig's settings with a flag


def _check_size(n: int, shard_size: int, workers: int | None, seed: int) -> int:
    """Validate the run's size settings (RunConfig's ranges) without building anything; the shard count."""
    return RunConfig(n=n, seed=seed, shard_size=shard_size, workers=workers).validate()


def _resume_check(metadata: dict):
    """The `prepare_output` check of --resume: the folder was written by a run with these options."""
    from synthtraj.store.outdir import read_plan
    from synthtraj.store.shards import MANIFEST, SCHEMA_VERSION, load_manifest, shard_metadata

    def check(d: Path) -> None:
        if not any(p.name != ".lock" for p in d.iterdir()):
            return
        plan, version = read_plan(d), SCHEMA_VERSION
        if plan is not None:
            old, version = plan["metadata"], plan.get("schema_version", 1)  # plans before version 2 had none
        elif (d / MANIFEST).is_file():
            manifest = load_manifest(d)
            old, version = manifest["metadata"], manifest["schema_version"]
        else:  # no plan left: the options recorded in the finished shards (unreadable ones are rewritten)
            found = [m for m in map(shard_metadata, sorted(d.glob("shard-*.mcap"))) if m is not None]
            old = found[0] if found else None
        if version != SCHEMA_VERSION:  # one set, one message layout
            raise ShardError(f"--resume: {d} holds shards of schema version {version}; this synthtraj writes "
                             f"version {SCHEMA_VERSION}; use --overwrite (or finish it with that synthtraj)")
        if old != metadata:
            diff = sorted(k for k in set(metadata) | set(old or {}) if (old or {}).get(k) != metadata.get(k))
            raise ShardError(f"--resume: {d} was generated with other options (differs in "
                             f"{', '.join(diff) or 'everything'}); use --overwrite")

    return check


def _finished(d: Path, n_shards: int) -> dict[int, dict]:
    """Shards of an interrupted (or complete) run that --resume keeps: those recorded in the journal (or the
    manifest) whose file on disk still has exactly the recorded size and sha256."""
    from synthtraj.store.outdir import read_journal, read_plan
    from synthtraj.store.shards import MANIFEST, kept_entry, load_manifest, shard_name

    if read_plan(d) is not None:
        recorded = read_journal(d)
    elif (d / MANIFEST).is_file():
        recorded = load_manifest(d)["shards"]
    else:
        recorded = []
    kept = {}
    for e in recorded:
        k = int(e["file"][6:12])
        if k < n_shards and e["file"] == shard_name(k) and kept_entry(d, e) is not None:
            kept[k] = e
    return kept


def _start_tasks(args: tuple, todo: list[int], workers: int,
                 engine: Callable[[tuple, list[int]], Iterator[dict]] | None
                 ) -> tuple[Iterator[dict], object]:
    """(manifest entries as shards finish, the process pool or None): the shards `todo` written by `engine`
    (Ray), in this process (one worker) or by a pool of `workers` processes, each set up from `args`."""
    if engine is not None:
        return engine(args, todo), None
    if workers == 1:
        _init_worker(*args)
        return map(_write_one, todo), None
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    pool = ctx.Pool(workers, initializer=_init_pool_worker, initargs=args)
    return pool.imap_unordered(_write_one, todo), pool


def _collect(d: Path, results: Iterator[dict], pool, entries: dict[int, dict],
             on_shard: Callable[[dict], None] | None) -> None:
    """Journal each finished shard's entry into `entries` (by shard number); on any failure, stop the tasks
    and the pool, and drop the plan if nothing finished. The temps of killed writers go in any case."""
    from synthtraj.store.outdir import append_journal, finish_plan, remove_temps

    try:
        for e in results:
            append_journal(d, e)
            entries[int(e["file"][6:12])] = e
            if on_shard:
                on_shard(e)
    except BaseException:
        if not entries:  # nothing finished (e.g. Ray never connected): leave no plan behind
            finish_plan(d)
        raise
    finally:
        if hasattr(results, "close"):  # an engine's generator: cancels its unfinished tasks
            results.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        remove_temps(d)  # no writer runs now: the temps of killed (and retried) writers go


def generate_dataset(out: str | os.PathLike, n: int, config, chain, seed: int = 0, shard_size: int = 1000,
                     workers: int | None = None, resume: bool = False, overwrite: bool = False,
                     on_shard: Callable[[dict], None] | None = None,
                     engine: Callable[[tuple, list[int]], Iterator[dict]] | None = None) -> dict:
    """Generate samples 0..n-1 of run `seed` into shards under `out`, one task per shard; returns the
    manifest. The same arguments give the same bytes for any `workers`; `resume` keeps the finished shards
    of an interrupted run with the same arguments (exactly as written) and writes the rest. The folder is
    locked for the run: a second run on it fails at once. `on_shard(entry)` per shard done.
    `engine(args, shards)`, if given, runs `write_shard_task(args, k)` for each shard k elsewhere (Ray) and
    yields the manifest entries as they finish, instead of the local pool."""
    from synthtraj.generator.samples import check_chain
    from synthtraj.store.outdir import OutputLock, append_journal, finish_plan, prepare_output, write_plan
    from synthtraj.store.shards import MANIFEST, SCHEMA_VERSION, make_manifest, write_json_atomic

    n_shards = _check_size(n, shard_size, workers, seed)
    config.validate()
    check_chain(config, chain)
    metadata = run_metadata(config, chain, seed, n, shard_size)
    with OutputLock(out):
        d = prepare_output(out, resume=resume, overwrite=overwrite,
                           check=_resume_check(metadata) if resume else None)
        entries = _finished(d, n_shards) if resume else {}
        write_plan(d, metadata, n_shards, SCHEMA_VERSION)
        for k in sorted(entries):
            append_journal(d, entries[k])
            if on_shard:
                on_shard(entries[k])
        (d / MANIFEST).unlink(missing_ok=True)  # a resumed complete run is rewritten as planned
        todo = [k for k in range(n_shards) if k not in entries]
        workers = min(workers or os.cpu_count() or 1, max(len(todo), 1))
        args = (config, chain, seed, str(d), metadata, n, shard_size)
        _collect(d, *_start_tasks(args, todo, workers, engine), entries, on_shard)
        manifest = make_manifest([entries[k] for k in range(n_shards)], metadata, shard_size)
        write_json_atomic(d / MANIFEST, manifest)
        finish_plan(d)
    return manifest
