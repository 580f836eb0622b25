"""Compress a collection of datasets on a Dask cluster.

A museum's or a lab's collection is thousands of captures, each tens of
seconds on two cores; :func:`compress_datasets` hands them to the workers of
a ``dask.distributed`` cluster, one task a dataset, and gathers one table
of results::

    from dask.distributed import Client
    import eigenlight.dask

    client = Client("tcp://scheduler.example.org:8786")     # or LocalCluster()
    table = eigenlight.dask.compress_datasets(
        ["/data/coins/c001", "/data/coins/c002/lights.lp"], client=client,
        output_dir="/data/models")

Each model is the file ``eigenlight compress`` writes for its dataset with
the same options, byte for byte (compression is deterministic whatever the
thread count or machine). A dataset that fails becomes a row with its error
and the others go on; run the same call again and the models already
written are skipped (their files are written atomically, so one that exists
is whole), so a collection is finished by calling again after a crash.

One capture too big for one machine's time is split instead by
:func:`compress_tiled`: its images are decoded once into a shared stage
file by several tasks, every machine fits the same model and projects one
row tile of the pixels, and one task assembles the model from the tiles --
the same bytes as ``eigenlight compress`` of the whole capture::

    summary = eigenlight.dask.compress_tiled(
        "/data/big/dome", "/data/models/dome.safetensors", client=client)

Needs the ``dask`` extra: ``pip install "./python[dask]"``. Every worker
needs the same: eigenlight (built from the same source, so that models are
the same bytes) and ``dask[distributed]`` of the client's version, the
datasets' paths readable and the output folder writable as the client names
them (a shared file system). The library uses every core of a worker's
machine for one dataset: start workers with ``--nthreads 1`` (one dataset
at a time per machine) and with memory for the ``memory`` option (1 GiB by
default) and the model.
"""

from __future__ import annotations

import inspect
import os
import shutil
import typing
import time
import uuid
from typing import Any, Callable, Dict, List, Literal, Optional, Sequence, Union

from . import PathLike, _eigenlight, compress_dataset

try:
    import distributed
except ImportError as e:  # pragma: no cover - a clear message instead
    raise ImportError(
        "eigenlight.dask needs dask.distributed: pip install 'eigenlight[dask]'"
        " (from the repository: pip install './python[dask]')"
    ) from e

__all__ = ["compress_datasets", "compress_tiled", "model_path", "COLUMNS"]

#: The columns of the table :func:`compress_datasets` returns, in order.
COLUMNS = (
    "dataset",  # the dataset's path, as given
    "output",  # the model file's path
    "status",  # 'done', 'skipped' (the model was there) or 'failed'
    "error",  # for 'failed': the exception's type and message; else None
    "seconds",  # wall time of the task on its worker (compress and write)
    "worker",  # the worker's address (None when not run on a worker)
    "width",
    "height",
    "lights",
    "components",
    "clusters",
    "bytes_per_pixel",  # of the model file ('done' rows; else None)
)

_EXTENSION = ".safetensors"


def _name(dataset: str) -> str:
    """A dataset's model name: a folder's own name, a light file's stem."""
    p = os.path.normpath(dataset)
    if os.path.isdir(p) or not p.lower().endswith(".lp"):
        return os.path.basename(p)
    return os.path.splitext(os.path.basename(p))[0]


def model_path(dataset: PathLike, output_dir: Optional[PathLike] = None) -> str:
    """Where :func:`compress_datasets` writes a dataset's model: beside the
    dataset (``coins/c001`` -> ``coins/c001.safetensors``, ``c002/scan.lp``
    -> ``c002/scan.safetensors``), or ``output_dir/<name>.safetensors``
    with the same name."""
    d = os.fspath(dataset)
    name = _name(d) + _EXTENSION
    if output_dir is not None:
        return os.path.join(os.fspath(output_dir), name)
    return os.path.join(os.path.dirname(os.path.normpath(d)), name)


def _row(dataset: str, output: str, **values: Any) -> Dict[str, Any]:
    row: Dict[str, Any] = dict.fromkeys(COLUMNS)
    row.update(dataset=dataset, output=output, **values)
    return row


def _compress_one(dataset: str, output: str, overwrite: bool, options: Dict[str, Any]) -> Dict[str, Any]:
    """One task: the dataset's model written to ``output`` (unless it is
    there already); any exception becomes a 'failed' row."""
    start = time.perf_counter()
    worker = _worker()
    if not overwrite and os.path.exists(output):
        return _row(dataset, output, status="skipped", worker=worker,
                    seconds=time.perf_counter() - start)
    try:
        model = compress_dataset(dataset, **options)
        folder = os.path.dirname(output)
        if folder:
            os.makedirs(folder, exist_ok=True)
        model.save(output)
    except Exception as e:  # one dataset's failure is its row, not the run's
        return _row(dataset, output, status="failed", error=f"{type(e).__name__}: {e}",
                    worker=worker, seconds=time.perf_counter() - start)
    return _row(
        dataset, output, status="done", worker=worker, seconds=time.perf_counter() - start,
        width=model.width, height=model.height, lights=model.lights,
        components=model.components, clusters=model.clusters,
        bytes_per_pixel=model.bytes_per_pixel,
    )


def _checked_options(options: Dict[str, Any]) -> Dict[str, Any]:
    """The options as ``compress_dataset`` takes them, checked here (an
    unknown name is a TypeError, a bad value a ValueError) before any task
    is sent."""
    signature = inspect.signature(compress_dataset)
    if "progress" in options:
        raise TypeError("progress is not sent to workers: use on_result= for a callback per dataset")
    signature.bind("dataset", **options)  # TypeError names an unknown option
    from . import _options

    arguments = {k: p.default for k, p in signature.parameters.items() if k != "path"}
    arguments.update(options)
    _options(arguments)  # ValueError names a bad value
    # String options against their Literal types (the workers would refuse
    # each dataset alike).
    hints = typing.get_type_hints(compress_dataset)
    for name, value in options.items():
        allowed = _literals(hints.get(name))
        if allowed and isinstance(value, str) and value not in allowed:
            raise ValueError(f"unknown {name}={value!r}: use {', '.join(map(repr, allowed))}")
    return dict(options)


def _native(options: Dict[str, Any]) -> tuple:
    """(encoding, drop_below_horizon, the shared options) as the native
    module takes them, from ``compress_dataset``'s keyword options."""
    from . import _encoding, _options

    signature = inspect.signature(compress_dataset)
    arguments = {k: p.default for k, p in signature.parameters.items() if k != "path"}
    arguments.update(options)
    encoding = _encoding(arguments["encoding"], arguments["input_color"]) or "srgb"
    return encoding, bool(arguments["drop_below_horizon"]), _options(arguments)


def _literals(hint: Any) -> tuple:
    """The strings a type hint's Literal parts allow (inside Optional/Union)."""
    if typing.get_origin(hint) is Literal:
        return typing.get_args(hint)
    return tuple(v for arg in typing.get_args(hint) for v in _literals(arg))


def _outputs(
    datasets: List[str], output_dir: Optional[PathLike], outputs: Optional[Sequence[PathLike]]
) -> List[str]:
    if outputs is not None:
        if output_dir is not None:
            raise ValueError("give output_dir or outputs, not both")
        paths = [os.fspath(o) for o in outputs]
        if len(paths) != len(datasets):
            raise ValueError(f"{len(datasets)} datasets but {len(paths)} outputs: give one output per dataset")
    else:
        paths = [model_path(d, output_dir) for d in datasets]
    for p in paths:
        if not p.lower().endswith(_EXTENSION):
            raise ValueError(f"{p}: a model file is named *{_EXTENSION}")
    seen: Dict[str, int] = {}
    for i, p in enumerate(paths):
        key = os.path.normcase(os.path.abspath(p))
        if key in seen:
            raise ValueError(
                f"datasets {datasets[seen[key]]!r} and {datasets[i]!r} would both write {p}:"
                " give outputs= (one path per dataset)"
            )
        seen[key] = i
    return paths


def _worker() -> Optional[str]:
    try:
        return distributed.get_worker().address
    except ValueError:  # run outside a worker (a test, a local call)
        return None


def _tiled_plan(dataset: str, native: tuple) -> Dict[str, Any]:
    return _eigenlight.tiling_plan(dataset, *native)


def _tiled_stage(dataset: str, native: tuple, stage: str, values: str, images: List[int]) -> Dict[str, Any]:
    start = time.perf_counter()
    whole = _eigenlight.stage_images(dataset, *native, stage, values, images)
    return {"step": "stage", "images": len(images), "whole": whole,
            "seconds": time.perf_counter() - start, "worker": _worker()}


def _tiled_tile(dataset: str, native: tuple, stage: Optional[str], values: str,
                first_row: int, rows: int, output: str) -> Dict[str, Any]:
    start = time.perf_counter()
    t = _eigenlight.compress_tile(dataset, *native, stage, values, first_row, rows, output)
    return {"step": "tile", **t, "seconds": time.perf_counter() - start, "worker": _worker()}


def _tiled_assemble(dataset: str, native: tuple, stage: Optional[str], values: str,
                    tiles: List[str], output: str) -> Dict[str, Any]:
    start = time.perf_counter()
    model = _eigenlight.compress_from_tiles(dataset, *native, stage, values, tiles)
    folder = os.path.dirname(output)
    if folder:
        os.makedirs(folder, exist_ok=True)
    model.save(output)
    return {"step": "assemble", "seconds": time.perf_counter() - start, "worker": _worker(),
            "width": model.width, "height": model.height, "lights": model.lights,
            "components": model.components, "clusters": model.clusters,
            "bytes_per_pixel": model.bytes_per_pixel}


def _make_work(folder: str) -> None:
    os.makedirs(folder, exist_ok=True)


def _remove(folder: str) -> None:
    shutil.rmtree(folder, ignore_errors=True)


def _client(client: Union["distributed.Client", str, None]) -> tuple:
    """The client to use, and the one made here (to close), if any."""
    if isinstance(client, str):
        made = distributed.Client(client)
        return made, made
    if client is None:
        try:
            return distributed.get_client(), None
        except ValueError:
            raise ValueError(
                "no Dask client: pass client=distributed.Client('tcp://scheduler:8786') (or its"
                " address), or make one first (distributed.Client(distributed.LocalCluster()))"
            ) from None
    return client, None


def compress_tiled(
    dataset: PathLike,
    output: PathLike,
    *,
    client: Union["distributed.Client", str, None] = None,
    tiles: Optional[int] = None,
    stage_parts: Optional[int] = None,
    work_dir: Optional[PathLike] = None,
    overwrite: bool = False,
    keep_work: bool = False,
    **options: Any,
) -> Dict[str, Any]:
    """Compresses one capture on the cluster's machines, split into row
    tiles, and writes its model to ``output``: the same bytes as
    ``eigenlight compress`` (or :func:`eigenlight.compress_dataset`) of the
    whole capture with the same options.

    The steps, each a set of Dask tasks:

    1. *stage* (``stage_parts`` tasks): the images decoded once into one
       stage file in ``work_dir`` (8-bit codes, f16 or f32 a value: 3, 6 or
       12 bytes a pixel and light), each task its share of the images --
       only for datasets that ``eigenlight compress`` stages (past
       ``memory`` MiB, not PFM);
    2. *tiles* (``tiles`` tasks): each machine makes the same fit --
       settings by cross-validation, statistics, bases, clusters, fold, all
       from a sample of the pixels read from the stage, deterministic -- and
       projects only its rows into a tile file (f32: 4 bytes a coefficient
       and pixel, before the rate--distortion cut);
    3. *assemble* (one task): the same fit once more, the tiles read in
       row order in place of projecting, then the 8-bit codes, the
       rate--distortion choice and the coded planes, as one machine makes
       them; the model written atomically. ``work_dir`` is then removed.

    What it saves is the projection and the decoding, shared by the tasks;
    every task pays the fit, and the assembly codes the planes alone, so it
    pays on big captures (tens of megapixels) more than on small ones.

    Args:
        dataset: a folder holding one ``.lp`` file, or the file, as the
            workers see it (a shared file system).
        output: the model file (``*.safetensors``), as the workers see it.
        client: as :func:`compress_datasets`.
        tiles: row tiles (default: one per worker; at most the rows).
        stage_parts: stage tasks (default: one per worker; at most the
            images).
        work_dir: a folder on the shared file system for this call's
            own folder of the stage and the tiles (``eigenlight-tiles-<id>``
            in it; default: ``<output>.tiles-<id>`` beside the model); that
            folder is removed at the end unless ``keep_work``, nothing else
            in ``work_dir``.
        overwrite: compress again where the model exists (default: skip,
            ``status`` 'skipped').
        **options: :func:`eigenlight.compress_dataset`'s options.

    Returns:
        A dict with :data:`COLUMNS` (``status`` 'done' or 'skipped',
        ``seconds`` the whole call's wall time, ``worker`` the assembling
        worker) and ``steps``: one dict per task (``step`` 'stage', 'tile'
        or 'assemble', its ``seconds`` and ``worker``).

    Raises:
        TypeError, ValueError: bad options (before any task), or the first
            failing task's exception (the work folder removed).
    """
    start = time.perf_counter()
    dataset_s, output_s = os.fspath(dataset), os.fspath(output)
    if not output_s.lower().endswith(_EXTENSION):
        raise ValueError(f"{output_s}: a model file is named *{_EXTENSION}")
    for name, value in (("tiles", tiles), ("stage_parts", stage_parts)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"{name}={value!r}: give a whole number of at least 1 (or None)")
    native = _native(_checked_options(options))
    client, own = _client(client)
    try:
        if not overwrite and client.submit(os.path.exists, output_s, pure=False).result():
            return {**_row(dataset_s, output_s, status="skipped",
                           seconds=time.perf_counter() - start), "steps": []}
        run = uuid.uuid4().hex[:8]
        # A folder of this run's own, removed at the end: never the
        # caller's work_dir itself, which may hold other files.
        work = (os.path.join(os.fspath(work_dir), f"eigenlight-tiles-{run}")
                if work_dir is not None else f"{output_s}.tiles-{run}")
        workers = max(1, len(client.scheduler_info().get("workers", {})))
        plan = client.submit(_tiled_plan, dataset_s, native, pure=False).result()
        steps: List[Dict[str, Any]] = []
        submitted: List[Any] = []

        def submit(*args: Any, **kwargs: Any):
            f = client.submit(*args, pure=False, **kwargs)
            submitted.append(f)
            return f

        try:
            # Made once, here; the tasks never make it again, so one still
            # running after a failure (Dask cannot stop a running task)
            # fails on the removed folder instead of leaving files behind.
            submit(_make_work, work).result()
            stage, values = None, plan["stage_values"] or "codes"
            if plan["stage_values"] is not None:
                groups = _eigenlight.row_tiles(plan["lights"], stage_parts or workers)
                for attempt in (values, "f16"):
                    stage = os.path.join(work, f"stage-{attempt}.bin")
                    futures = [submit(_tiled_stage, dataset_s, native, stage, attempt,
                                      list(range(a, a + n)), key=f"eigenlight-stage-{run}-{attempt}-{i}")
                               for i, (a, n) in enumerate(groups)]
                    done = client.gather(futures)
                    steps.extend(done)
                    values = attempt
                    if all(d["whole"] for d in done) or attempt != "codes":
                        break
                    # A picture that is not 8-bit: the whole stage in f16.
                    submit(os.remove, stage).result()
            rows = _eigenlight.row_tiles(plan["height"], tiles or workers)
            paths = [os.path.join(work, f"tile-{i:05d}.bin") for i in range(len(rows))]
            futures = [submit(_tiled_tile, dataset_s, native, stage, values, r0, n, path,
                              key=f"eigenlight-tile-{run}-{i}")
                       for i, ((r0, n), path) in enumerate(zip(rows, paths))]
            steps.extend(client.gather(futures))
            made = submit(_tiled_assemble, dataset_s, native, stage, values, paths, output_s,
                          key=f"eigenlight-assemble-{run}").result()
            steps.append(made)
        finally:
            # A failed task: the others stopped before their folder goes.
            client.cancel([f for f in submitted if not f.done()])
            if not keep_work:
                client.submit(_remove, work, pure=False).result()
        info = {k: made[k] for k in ("width", "height", "lights", "components", "clusters",
                                     "bytes_per_pixel")}
        return {**_row(dataset_s, output_s, status="done", worker=made["worker"],
                       seconds=time.perf_counter() - start, **info), "steps": steps}
    finally:
        if own is not None:
            own.close()


def _table(rows: List[Dict[str, Any]], as_dataframe: Optional[bool]):
    if as_dataframe is False:
        return rows
    try:
        import pandas
    except ImportError:
        if as_dataframe:
            raise ImportError("as_dataframe=True needs pandas: pip install pandas") from None
        return rows
    return pandas.DataFrame(rows, columns=list(COLUMNS))


def compress_datasets(
    datasets: Sequence[PathLike],
    *,
    client: Union["distributed.Client", str, None] = None,
    output_dir: Optional[PathLike] = None,
    outputs: Optional[Sequence[PathLike]] = None,
    overwrite: bool = False,
    as_dataframe: Optional[bool] = None,
    on_result: Optional[Callable[[Dict[str, Any]], object]] = None,
    **options: Any,
):
    """Compresses each dataset (a folder holding one ``.lp`` file, or the
    ``.lp`` file) as one Dask task and writes its model.

    Args:
        datasets: the datasets' paths, as the workers see them.
        client: a ``dask.distributed.Client``, a scheduler address
            (``"tcp://host:8786"``: a client is made for the call and
            closed), or None for the current client (``Client(...)`` made
            before, or a ``LocalCluster``'s).
        output_dir: write every model there as ``<name>.safetensors``
            (:func:`model_path`); default: beside its dataset.
        outputs: or one model path per dataset.
        overwrite: compress again where a model exists (default: skip it,
            status 'skipped', so a call repeated after a crash resumes; a
            model made with other options is skipped too: delete it).
        as_dataframe: return a pandas DataFrame (None: when pandas is
            installed) or a list of dicts (False).
        on_result: called on the calling thread with each row as its task
            ends (in the order they end), e.g. to print progress.
        **options: :func:`eigenlight.compress_dataset`'s options (the
            command line's ``compress`` options), the same for every
            dataset; checked before any task is sent.

    Returns:
        One row per dataset, in the order given, with the columns
        :data:`COLUMNS`: a failed dataset's row says why (its exception, or
        the worker's death) and the others go on.

    Raises:
        TypeError, ValueError: unknown or bad options, two datasets writing
            one model file, outputs not named ``*.safetensors``, no client.
    """
    paths = [os.fspath(d) for d in datasets]
    targets = _outputs(paths, output_dir, outputs)
    opts = _checked_options(options)
    if on_result is not None and not callable(on_result):
        raise ValueError(f"on_result must be callable, not {type(on_result).__name__}")
    client, own = _client(client)
    try:
        run = uuid.uuid4().hex[:8]
        futures = [
            client.submit(_compress_one, d, o, overwrite, opts, pure=False,
                          key=f"eigenlight-compress-{_name(d)}-{i}-{run}")
            for i, (d, o) in enumerate(zip(paths, targets))
        ]
        index = {f.key: i for i, f in enumerate(futures)}
        rows: List[Optional[Dict[str, Any]]] = [None] * len(futures)
        for f in distributed.as_completed(futures):
            i = index[f.key]
            if f.status == "finished":
                row = f.result()
            else:  # the task itself died: a worker lost, the task cancelled
                e = f.exception() if f.status == "error" else None
                error = f"{type(e).__name__}: {e}" if e is not None else f"task {f.status}"
                row = _row(paths[i], targets[i], status="failed", error=error)
            rows[i] = row
            f.release()
            if on_result is not None:
                on_result(row)
    finally:
        if own is not None:
            own.close()
    return _table([r for r in rows if r is not None], as_dataframe)
