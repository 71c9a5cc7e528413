"""The Ray engine of :func:`ppl_ood.parallel.run_tasks`: the same tasks on a Ray cluster.

A task is a top-level function of its arguments that reads input files, writes its outputs and
returns a small record (dataset shards, model training with its ensemble members, predictions,
NLL, drives). On Ray nothing assumes a shared filesystem:

* **inputs travel by reference**: every argument that names an existing file or folder (a
  ``str`` with a path separator, or a :class:`~pathlib.Path`) is read once by the driver, put in
  Ray's object store, and written by the worker into a private temporary folder, at the same
  path relative to the driver's working directory (paths outside it go under a folder
  ``_ppl_ood_abs_<random>/`` whose name is drawn afresh for every call, so no path a user types
  can land there; the working directory itself, ``/`` and their parents are never shipped);
* the worker runs the task with that folder as its working directory, so relative paths mean
  the same thing there as on the driver (absolute ones are rewritten to their copies), and the
  folders of the outputs exist as the task expects;
* **outputs come back to the driver**: every file the task created or changed, and every input
  file it deleted, is returned with the result; the driver writes them atomically at their real
  paths, mapped back by a table built from the task's own arguments (a file under the random
  folder that no argument names is refused, never written; every other path stays inside the
  working directory): data files first, ``*.json`` records after them, ``meta.json`` last (so a
  checkpoint is complete before it says so), and only then reports the task done, so resume
  works as it does locally. Paths of the worker's folder inside returned JSON files (a
  checkpoint's provenance) are mapped back to the driver's paths (``meta.json`` sealed
  again). A task that raises still returns what it wrote (an interrupted training's resume
  state), then the error is raised here. The worker's folder is removed.

Ray retries a task whose worker died (``max_retries``); its partial files are lost with the
worker (the retry starts the task over). A task that raised is not retried. A task runs with
one CPU and one torch thread, as a local worker does, and with ``num_gpus`` GPUs when asked
(``--device`` off the CPU), so that Ray gives it a GPU. The same arguments give
the same outputs, byte for byte, whatever the engine (the tasks are pure functions of them).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["ABS_DIR", "LocalCluster", "RayUnavailable", "connect", "ray_gpus", "run_on_ray"]

ABS_DIR = "_ppl_ood_abs"
"""The prefix of the folder (``ABS_DIR_<random hex>``) of the paths outside the working dir."""


def new_abs_dir() -> str:
    import secrets

    return f"{ABS_DIR}_{secrets.token_hex(8)}"
"""Where a worker puts copies of paths outside the driver's working directory."""

MAX_RETRIES = 3


class RayUnavailable(RuntimeError):
    """Ray is not installed, or its cluster cannot be reached."""


def connect(address: str | None) -> None:
    """Connect this process to a Ray cluster (``None``: start a local one), once.

    Raises:
        RayUnavailable: Naming ``--ray-address`` and the fix.
    """
    try:
        import ray
    except ImportError:
        raise RayUnavailable(
            "--backend ray: Ray is not installed; pip install 'ppl-ood[ray]' (or "
            "--backend local)"
        ) from None
    if ray.is_initialized():
        return
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as err:
        where = f"the cluster at {address}" if address else "a local Ray instance"
        raise RayUnavailable(
            f"--ray-address: cannot connect to {where} ({str(err).splitlines()[0]}); start it "
            "with `ray start --head` and pass its address, e.g. --ray-address 10.0.0.1:6379"
        ) from None


# ----------------------------------------------------------------------------- paths
def _looks_like_path(x: Any) -> bool:
    return isinstance(x, Path) or (isinstance(x, str) and os.sep in x and "\n" not in x)


def _target(path: str | Path, cwd: Path, abs_dir: str) -> tuple[str, bool]:
    """``(relative target in the worker folder, whether the argument must be rewritten)``."""
    a = Path(os.path.abspath(os.path.join(cwd, path)))
    try:
        rel = str(a.relative_to(cwd))
        return rel, Path(path).is_absolute() or os.path.normpath(str(path)) != rel
    except ValueError:
        return str(Path(abs_dir) / a.relative_to(a.anchor)), True


class WriteOutside(RuntimeError):
    """A task returned a file outside every path its arguments named: it is not written."""


def driver_path(rel: str, cwd: Path, abs_dir: str, roots: dict[str, str]) -> Path:
    """The driver path of a worker file ``rel``: by the task's table, never by a typed prefix.

    ``roots`` maps the worker paths of the task's arguments outside the working directory (and
    their folders) to their driver paths. A file under ``abs_dir`` is mapped through the
    longest root that holds it; one under no root is refused. Any other path lies inside
    ``cwd`` (``..`` cannot leave it).
    """
    parts = Path(rel).parts
    if parts and parts[0] == abs_dir:
        for r in sorted(roots, key=len, reverse=True):
            if rel == r or rel.startswith(r + os.sep):
                return Path(roots[r]) / os.path.relpath(rel, r) if rel != r else Path(roots[r])
        raise WriteOutside(
            f"a task returned {rel}, outside every path it was given; it was not written"
        )
    dest = Path(os.path.normpath(cwd / rel))
    if dest != cwd and cwd not in dest.parents:
        raise WriteOutside(f"a task returned {rel}, outside {cwd}; it was not written")
    return dest


def _plan(args: Any, cwd: Path, cache: dict, abs_dir: str) -> tuple[list, list, dict, dict]:
    """What one task needs: files to ship, folders, rewrites and its write-back table.

    Returns ``(ships [(rel, ref)], mkdirs, rewrites, roots)``; ``roots`` maps the worker paths
    of the arguments outside ``cwd`` to their driver paths (:func:`driver_path`).
    """
    import ray

    ships, mkdirs, rewrites, roots = [], [], {}, {}

    def ship_file(p: Path, rel: str) -> None:
        st = p.stat()
        key = (str(p), st.st_size, st.st_mtime_ns)
        if key not in cache:
            cache[key] = ray.put(p.read_bytes())
        ships.append((rel, cache[key]))

    def visit(x: Any) -> None:
        if isinstance(x, dict):
            for v in x.values():
                visit(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                visit(v)
        elif _looks_like_path(x):
            real = Path(os.path.abspath(os.path.join(cwd, x)))
            if real == cwd or real in cwd.parents or real == Path(real.anchor):
                return  # never ship the working directory, the root or a folder above them
            rel, rewrite = _target(x, cwd, abs_dir)
            if rewrite:
                rewrites[str(x)] = rel
            if Path(rel).parts[0] == abs_dir:  # the path and its folder (siblings: .lock, ...)
                roots[rel] = str(real)
                roots.setdefault(str(Path(rel).parent), str(real.parent))
            p = cwd / x if not Path(x).is_absolute() else Path(x)
            if p.is_file():
                ship_file(p, rel)
            elif p.is_dir():
                for f in sorted(q for q in p.rglob("*") if q.is_file()):
                    ship_file(f, str(Path(rel) / f.relative_to(p)))
                mkdirs.append(rel)
            else:
                mkdirs.append(str(Path(rel).parent))

    visit(args)
    return ships, mkdirs, rewrites, roots


def _rewrite(x: Any, table: dict[str, str]) -> Any:
    if isinstance(x, dict):
        return {k: _rewrite(v, table) for k, v in x.items()}
    if isinstance(x, list):
        return [_rewrite(v, table) for v in x]
    if isinstance(x, tuple):
        return tuple(_rewrite(v, table) for v in x)
    if isinstance(x, (str, Path)) and str(x) in table:
        return type(x)(table[str(x)])
    return x


# ----------------------------------------------------------------------------- worker
def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _unmap_json(data: bytes, rel: str, root: Path, driver_cwd: str, abs_dir: str) -> bytes:
    """A JSON output with the worker folder's paths replaced by the driver's (resealed)."""
    text = data.decode("utf-8")
    if str(root) not in text:
        return data
    text = text.replace(f"{root}/{abs_dir}", "").replace(str(root), driver_cwd)
    import json

    from ppl_ood.checkpoint import metadata_sha256
    from ppl_ood.config import SEAL, json_sha256

    try:
        obj = json.loads(text)
    except ValueError:
        return text.encode("utf-8")
    # a seal covers the paths: a checkpoint's meta.json, a sealed JSON (train_request.json, ...)
    if Path(rel).name == "meta.json" and isinstance(obj, dict) and "meta_sha256" in obj:
        obj["meta_sha256"] = metadata_sha256(obj)
        text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False)
    elif isinstance(obj, dict) and SEAL in obj:
        body = {k: v for k, v in obj.items() if k != SEAL}
        text = json.dumps(body | {SEAL: json_sha256(body)}, indent=1, sort_keys=True,
                          allow_nan=False) + "\n"  # fmt: skip
    return text.encode("utf-8")


def _call(
    fn: Callable,
    args: tuple,
    ships: list,
    mkdirs: list,
    rewrites: dict,
    driver_cwd: str,
    abs_dir: str = ABS_DIR,
) -> tuple:
    """Run ``fn(*args)`` in a private folder laid out like the driver's; return its files.

    Returns ``(result, outputs, deleted, error)``: ``error`` is the exception the task raised
    (then ``result`` is None), returned beside the files it wrote before it.
    """
    import ray

    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    old = os.getcwd()
    root = Path(tempfile.mkdtemp(prefix="ppl_ood_task_"))
    try:
        shipped = {}
        refs = [ref for _, ref in ships]
        for (rel, _), data in zip(ships, ray.get(refs) if refs else []):
            dest = root / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(data)
            shipped[rel] = _sha(data)
        for rel in mkdirs:
            (root / rel).mkdir(parents=True, exist_ok=True)
        table = {orig: str(root / rel) for orig, rel in rewrites.items()}
        os.chdir(root)
        result, error = None, None
        try:
            result = fn(*_rewrite(args, table))
        except Exception as err:  # returned with the files written so far
            error = err
        outputs, seen = {}, set()
        for f in sorted(q for q in root.rglob("*") if q.is_file()):
            rel = str(f.relative_to(root))
            seen.add(rel)
            data = f.read_bytes()
            if shipped.get(rel) != _sha(data):
                outputs[rel] = (
                    _unmap_json(data, rel, root, driver_cwd, abs_dir)
                    if rel.endswith(".json")
                    else data
                )
        deleted = sorted(set(shipped) - seen)
        back = {v: k for k, v in table.items()}
        return _rewrite(result, back), outputs, deleted, error
    finally:
        os.chdir(old)
        shutil.rmtree(root, ignore_errors=True)


def write_back(
    outputs: dict[str, bytes],
    deleted: list[str],
    cwd: Path,
    abs_dir: str = ABS_DIR,
    roots: dict[str, str] | None = None,
) -> None:
    """Write a task's files at their driver paths, atomically, records last.

    Every path is mapped (:func:`driver_path`) before anything is written, so a task that
    returned a file outside its paths writes nothing.
    """
    from ppl_ood.atomic import atomic_path

    def order(rel: str) -> tuple:
        name = Path(rel).name
        return (name == "meta.json", name.endswith(".json"), rel)

    roots = roots or {}
    dests = {rel: driver_path(rel, cwd, abs_dir, roots) for rel in [*outputs, *deleted]}
    for rel in sorted(outputs, key=order):
        dest = dests[rel]
        dest.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dest) as tmp:
            Path(tmp).write_bytes(outputs[rel])
    for rel in deleted:
        dests[rel].unlink(missing_ok=True)


# ----------------------------------------------------------------------------- driver
def run_on_ray(
    fn: Callable[..., Any],
    tasks: Sequence[tuple],
    address: str | None,
    bar: Any,
    on_result: Callable[[int, Any], None] | None,
    num_gpus: float = 0,
) -> list[Any]:
    """Run ``fn(*task)`` for every task on Ray; results in task order (see the module doc).

    ``num_gpus``: GPUs each task asks Ray for (else Ray hides the GPUs from it).
    """
    connect(address)
    import ray

    remote = ray.remote(num_cpus=1, num_gpus=num_gpus, max_retries=MAX_RETRIES)(_call)
    cwd = Path.cwd()
    cache: dict = {}
    pending, tables = {}, {}
    abs_dir = new_abs_dir()
    for i, task in enumerate(tasks):
        ships, mkdirs, rewrites, tables[i] = _plan(task, cwd, cache, abs_dir)
        pending[remote.remote(fn, tuple(task), ships, mkdirs, rewrites, str(cwd), abs_dir)] = i
    results: list[Any] = [None] * len(tasks)
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            i = pending.pop(ref)
            try:
                result, outputs, deleted, error = ray.get(ref)
            except ray.exceptions.RayTaskError as err:
                raise err.as_instanceof_cause() from None
            write_back(outputs, deleted, cwd, abs_dir, tables[i])
            if error is not None:  # what the task wrote before it failed is kept
                raise error
            results[i] = result
            if on_result is not None:
                on_result(i, result)
            bar.update(1)
    except BaseException:
        for ref in pending:  # an error or Ctrl-C: stop the rest; finished tasks are written
            ray.cancel(ref, force=True)
        raise
    return results


# ----------------------------------------------------------------------------- a local cluster
class LocalCluster:
    """A Ray cluster of this machine for tests and benchmarks: a head and more nodes.

    Each node is a ``ray start --block`` process of its own process group, with ``num_cpus``
    CPUs and a small object store, under one short temporary folder, with token authentication
    and a fresh token (also set in this process's environment while the cluster runs, so that
    :func:`connect` reaches it). :meth:`stop` stops exactly the process groups it started
    (SIGTERM, then SIGKILL after ``grace`` seconds) and restores the environment.

    Example::

        with LocalCluster(nodes=2) as cluster:
            run_tasks(fn, tasks, backend="ray", address=cluster.address)
    """

    ENV_KEYS = ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_USAGE_STATS_ENABLED")

    def __init__(self, nodes: int = 2, num_cpus: int = 1, object_store_mb: int = 200,
                 grace: float = 10.0) -> None:  # fmt: skip
        self.nodes, self.num_cpus, self.grace = nodes, num_cpus, grace
        self.object_store = str(object_store_mb * 2**20)
        self.procs: list = []
        self.address = ""
        self._saved: dict[str, str | None] = {}
        self._tmp = ""
        self._log = None

    def _start(self, extra: list[str]) -> None:
        import subprocess
        import sys

        ray_cli = str(Path(sys.executable).with_name("ray"))
        cmd = [ray_cli, "start", "--block", "--num-cpus", str(self.num_cpus),
               "--object-store-memory", self.object_store, "--disable-usage-stats",
               *extra]  # fmt: skip
        proc = subprocess.Popen(cmd, env=os.environ.copy(), stdout=self._log,
                                stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
        self.procs.append(proc)

    def start(self) -> LocalCluster:
        """Start the head, wait for it, add the other nodes, wait until all are alive."""
        import secrets
        import socket
        import time


        self._saved = {k: os.environ.get(k) for k in self.ENV_KEYS}
        os.environ.update({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16),
                           "RAY_USAGE_STATS_ENABLED": "0"})  # fmt: skip
        self._tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths are short
        self._log = open(Path(self._tmp) / "nodes.log", "w")  # noqa: SIM115 - closed in stop()
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.address = f"127.0.0.1:{port}"
        try:
            self._start(["--head", "--port", str(port), "--temp-dir", self._tmp,
                         "--include-dashboard=false"])  # fmt: skip
            deadline = time.time() + 120
            while True:
                with socket.socket() as s:
                    if s.connect_ex(("127.0.0.1", port)) == 0:
                        break
                if self.procs[0].poll() is not None or time.time() > deadline:
                    raise RayUnavailable(f"the Ray head did not start; see {self._tmp}/nodes.log")
                time.sleep(0.2)
            for _ in range(self.nodes - 1):
                self._start(["--address", self.address])
            connect(self.address)
            self._wait_for_nodes()
        except BaseException:
            self.stop()
            raise
        return self

    def add_node(self) -> None:
        """Start one more node of ``num_cpus`` CPUs and wait until it is alive."""
        self._start(["--address", self.address])
        self.nodes += 1
        self._wait_for_nodes()

    def _wait_for_nodes(self, timeout: float = 120.0) -> None:
        """Wait until ``nodes`` nodes are alive."""
        import time

        import ray

        deadline = time.time() + timeout
        while len([n for n in ray.nodes() if n["Alive"]]) < self.nodes:
            if time.time() > deadline:
                raise RayUnavailable(f"Ray nodes did not join; see {self._tmp}/nodes.log")
            time.sleep(0.2)

    def stop(self) -> None:
        """Disconnect, stop the process groups this cluster started, restore the environment."""
        import signal
        import subprocess
        import time

        try:
            import ray

            ray.shutdown()
        except ImportError:  # pragma: no cover
            pass
        for p in reversed(self.procs):  # the other nodes first, then the head
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        deadline = time.time() + self.grace
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs:  # whatever SIGTERM left of each group
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=30)
        self.procs = []
        if self._log is not None:
            self._log.close()
            self._log = None
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        self._saved = {}
        if self._tmp:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = ""

    def __enter__(self) -> LocalCluster:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def ray_gpus(device: str | None, address: str | None = None) -> float:
    """GPUs a task on ``device`` asks Ray for: 0 on the CPU, 1 on CUDA.

    For ``auto``: 1 only when the cluster has a GPU (a task asking for one on a cluster
    without any would never be scheduled).
    """
    if device in (None, "cpu"):
        return 0
    if device == "auto":
        connect(address)
        import ray

        return 1 if ray.cluster_resources().get("GPU", 0) > 0 else 0
    return 1
