"""cleartrace: record, read, replay and analyze AdaClearGrasp episodes from Python.

One episode is one MCAP file (docs/FORMAT.md). The package is the Rust
toolkit compiled into an extension module: recording, reading, validation,
export and replay are the same code as the ``cleartrace`` command line
(installed with the package), with the same messages.

    import cleartrace as ct

    with ct.Recorder("episode.mcap", header={"episode_id": "lab/0001", "source": "real", "scene": scene}) as rec:
        for k in range(steps):
            rec.write_step({...})       # a dict: image as PNG bytes or an HxWx3 uint8 array,
                                        # the trajectory as numpy arrays (ct.Trajectory)
        rec.finish({"success": True, "termination": "success"})

    ep = ct.read_episode("episode.mcap")
    ep.steps[0].trajectory.q_rad      # (N, 19) float64
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

import numpy as np

from . import _native
from ._native import FORMAT_VERSION, CleartraceError
from ._types import POSE_COLUMNS, Episode, Image, ReplayResult, Step, Trajectory

__version__: str = _native.__version__

__all__ = [
    "FORMAT_VERSION",
    "POSE_COLUMNS",
    "CleartraceError",
    "Episode",
    "Image",
    "Recorder",
    "ReplayResult",
    "Step",
    "Trajectory",
    "export",
    "inspect",
    "open_dataset",
    "read_episode",
    "replay",
    "validate",
]

PathLike = Union[str, "os.PathLike[str]"]


def _jsonable(x: Any) -> Any:
    """numpy scalars and small arrays inside the small parts (poses in
    `objects`, a camera pose) become plain JSON values."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serializable")


def _dumps(x: Any) -> str:
    return json.dumps(x, default=_jsonable, allow_nan=False)


def _text_parts(messages: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """Messages with a plain string `content` turned into one text part."""
    out = []
    for m in messages:
        m = dict(m)
        if isinstance(m.get("content"), str):
            m["content"] = [{"type": "text", "text": m["content"]}]
        out.append(m)
    return out


class Recorder:
    """Writes one episode step by step, with the Rust recorder: each step is
    one closed, compressed chunk, so a crash (even SIGKILL) loses at most the
    step being written, and ``cleartrace recover`` salvages the rest.

    ``header`` is a ``cleartrace.EpisodeHeader`` as a dict (docs/FORMAT.md);
    only ``episode_id`` is required. Left out, ``source`` is ``external``,
    the robot is the xArm7 + XHAND description, the format version and
    creation time are filled in, and without a ``scene`` the episode is
    marked as having none (it can then be read and analysed, not replayed).

    ``durability``: ``step`` (each step synced to disk before ``write_step``
    returns), ``episode`` (synced when the file closes) or ``none``.

    As a context manager it finishes the file on exit: if the block raised,
    with an ``interrupted`` outcome that names the exception, so the file is
    valid and says what happened.
    """

    def __init__(self, path: PathLike, header: Mapping[str, Any], durability: str = "step") -> None:
        self._inner = _native.Recorder(os.fspath(path), _dumps(dict(header)), durability)
        self.header: Dict[str, Any] = json.loads(self._inner.header_json())
        self.summary: Optional[Dict[str, Any]] = None

    @property
    def path(self) -> str:
        return os.fspath(self._inner.path)

    @property
    def steps_written(self) -> int:
        return self._inner.steps_written

    @property
    def finished(self) -> bool:
        return self._inner.finished

    def write_step(self, step: Mapping[str, Any]) -> None:
        """Writes one planning step and closes its chunk.

        ``step`` is a step of docs/FORMAT.md, "JSON Lines ingest", with:

        - ``step`` (defaults to the next index), ``t_ns``, ``t_end_ns``;
        - ``t_ns``, ``t_end_ns``, ``feedback``, ``target_lift_m`` (required);
        - ``image``: PNG or JPEG bytes, an ``(H, W, 3)`` uint8 array (encoded
          as PNG; other dtypes are refused), or ``{"format": "jpeg", "data":
          ..., "width": W, "height": H}``; left out (or None) for a robot
          without a camera, recorded as absent; optional ``depth``: an
          ``(H, W)`` float32 array in metres;
        - ``camera``, ``objects`` (each recorded as absent when left out);
          ``prompt`` (``template_version``,
          ``messages``; a message's ``content`` may be a string, and an
          ``image_url`` part with an empty ``image_sha256`` is this step's image);
        - ``vlm``: the exchange (``raw_reply``, ``request``, ``latency_s``,
          ``usage``, ...; ``source`` defaults to ``external``, the cache key
          is computed when left out);
        - ``action`` (``{"action": "push", "args": {...}}``) or ``error``,
          ``reason``;
        - ``trajectory``: a :class:`Trajectory` or a dict of its arrays (or
          ``samples`` and ``control_rate_hz`` as in the JSON Lines form);
        - ``feedback``, ``target_lift_m``, ``knocked_out``, ``objects_after``.

        A step that breaks the format's rules is refused with a
        :class:`CleartraceError` before anything of it is written.
        """
        s = dict(step)
        index = s.setdefault("step", self.steps_written)
        kwargs: Dict[str, Any] = {}
        image = s.pop("image", None)
        if image is None:
            pass  # no camera frame: recorded as absent, never as a blank image
        elif isinstance(image, np.ndarray):
            if image.dtype != np.uint8:
                # A silent cast would record a renderer's [0, 1] floats as black.
                raise ValueError(
                    f"step {index}: field `image`: the array has dtype {image.dtype}, expected uint8 "
                    "(for floats in [0, 1]: (np.clip(a, 0, 1) * 255).round().astype(np.uint8))"
                )
            if image.ndim != 3 or image.shape[2] != 3:
                raise ValueError(f"step {index}: field `image`: the array must be (H, W, 3) uint8, got shape {image.shape}")
            rgb = np.ascontiguousarray(image)
            kwargs.update(rgb=rgb.tobytes(), rgb_width=rgb.shape[1], rgb_height=rgb.shape[0])
            s["image"] = {"format": "png"}
        elif isinstance(image, (bytes, bytearray, memoryview)):
            data = bytes(image)
            fmt = "jpeg" if data[:2] == b"\xff\xd8" else "png"
            kwargs["image"] = data
            s["image"] = {"format": fmt}
        elif isinstance(image, Image):
            kwargs["image"] = bytes(image.data)
            s["image"] = {"format": image.format, "width": image.width, "height": image.height}
        elif isinstance(image, Mapping):
            image = dict(image)
            data = image.pop("data", None)
            if data is None:
                raise ValueError(f"step {index}: field `image`: the dict needs its bytes in `data`")
            kwargs["image"] = bytes(data)
            s["image"] = image
        else:
            raise ValueError(
                f"step {index}: field `image`: {type(image).__name__} is not PNG/JPEG bytes, "
                "an (H, W, 3) uint8 array, a dict with `data`, or None (no camera frame)"
            )
        depth = s.pop("depth", None)
        if depth is not None:
            if not np.issubdtype(np.asarray(depth).dtype, np.floating):
                raise ValueError(
                    f"step {index}: field `depth`: the array has dtype {np.asarray(depth).dtype}, expected float32 metres"
                )
            d = np.ascontiguousarray(depth, dtype="<f4")
            if d.ndim != 2:
                raise ValueError(f"step {index}: field `depth`: the array must be (H, W) float32, got shape {d.shape}")
            kwargs["depth"] = d.tobytes()
            s["depth"] = {"format": "32fc1", "width": d.shape[1], "height": d.shape[0]}
        traj = s.pop("trajectory", None)
        if traj is not None:
            if isinstance(traj, Mapping):
                traj = Trajectory(**traj)
            kwargs["columns"] = traj._columns()
            s["control_rate_hz"] = traj.control_rate_hz
            s.setdefault("samples", [])
        prompt = dict(s.get("prompt") or {})
        prompt.setdefault("template_version", "")
        prompt["messages"] = _text_parts(prompt.get("messages", []))
        s["prompt"] = prompt
        vlm = {
            "step": index,
            "source": "external",
            "request": {},
            "raw_reply": None,
            "latency_s": 0.0,
            "cache_key": "",
            "cache": "bypass",
            "attempts": 1,
        }
        vlm.update(s.get("vlm") or {})
        s["vlm"] = vlm
        s.setdefault("knocked_out", [])
        self._inner.write_step(_dumps(s), **kwargs)

    def finish(self, outcome: Optional[Mapping[str, Any]] = None, **fields: Any) -> Dict[str, Any]:
        """Writes the episode outcome, the index and the summary, and closes
        the file. ``outcome`` is a ``cleartrace.EpisodeOutcome`` as a dict (or
        keyword arguments); ``steps``, ``replans``, the lifts, the hold time,
        the episode and wall times and ``message`` default to what was
        recorded. Returns the file's summary (steps, messages, chunks, bytes)."""
        o = dict(outcome or {})
        o.update(fields)
        if "success" not in o:
            raise ValueError("finish(): the outcome needs `success`")
        o.setdefault("termination", "success" if o["success"] else "ended")
        self.summary = json.loads(self._inner.finish(_dumps(o)))
        return self.summary

    def abandon(self) -> Dict[str, Any]:
        """Closes the file without an outcome (``validate`` reports it incomplete)."""
        self.summary = json.loads(self._inner.abandon())
        return self.summary

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self.finished:
            return
        if exc_type is None:
            warnings.warn(
                f"{self.path}: the with block ended without finish(); closed with an interrupted outcome",
                stacklevel=2,
            )
            self._interrupt("the recording loop ended without finish()")
        else:
            self._interrupt(f"the recording loop raised {exc_type.__name__}: {exc}")

    def _interrupt(self, message: str) -> None:
        self.summary = json.loads(self._inner.finish_interrupted(message))


def _columns_episode(raw: Mapping[str, Any]) -> Episode:
    steps = []
    for s in raw["steps"]:
        m = json.loads(s["meta"])
        img = m["image"]
        depth = None
        if s["depth"] is not None:
            d = m["depth"]
            depth = Image(d["format"], d["width"], d["height"], s["depth"])
        steps.append(
            Step(
                index=m["observation"]["step"],
                observation=m["observation"],
                image=Image(img["format"], img["width"], img["height"], s["image"]),
                depth=depth,
                prompt=m["prompt"],
                vlm=m["vlm"],
                action=m["action"],
                trajectory=Trajectory._from_columns(m["trajectory"], s["columns"]),
                outcome=m["outcome"],
            )
        )
    return Episode(
        path=os.fspath(raw["path"]),
        header=json.loads(raw["header"]),
        steps=steps,
        outcome=None if raw["outcome"] is None else json.loads(raw["outcome"]),
        damage=raw["damage"],
        problems=list(raw["problems"]),
    )


def read_episode(path: PathLike) -> Episode:
    """Reads a whole episode file (any format version this build reads).
    Trajectories are numpy arrays; a truncated file gives every complete
    step, with ``damage`` saying what stopped the read."""
    return _columns_episode(_native.read_episode(os.fspath(path)))


def _paths(paths: Union[PathLike, Iterable[PathLike]]) -> List[str]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    return [os.fspath(p) for p in _native.mcap_files([os.fspath(p) for p in paths])]


def inspect(paths: Union[PathLike, Iterable[PathLike]]) -> List[Dict[str, Any]]:
    """What ``cleartrace inspect --json`` prints: one dict per episode file
    below ``paths`` (files or directories), from the summary and the index
    alone. A file that cannot be read gives ``{"path", "error"}``."""
    out = []
    for p in _paths(paths):
        try:
            out.append(json.loads(_native.inspect(p)))
        except CleartraceError as e:
            out.append({"path": p, "error": str(e)})
    return out


def validate(paths: Union[PathLike, Iterable[PathLike]]) -> List[Dict[str, Any]]:
    """``cleartrace validate``: per file ``{"path", "valid", "steps", "problems", "warnings"}``."""
    return [json.loads(_native.validate(p)) for p in _paths(paths)]


def export(
    runs: Union[PathLike, Iterable[PathLike]],
    out: PathLike,
    *,
    append: bool = False,
    run_name: Optional[str] = None,
    taxonomy_config: Optional[PathLike] = None,
    jobs: Optional[int] = None,
) -> Dict[str, Any]:
    """``cleartrace analyze export``: episode files (run directories or
    files) into the Parquet dataset at ``out`` (docs/DATASET.md). Returns
    the dataset's manifest (``dataset.json``)."""
    if isinstance(runs, (str, os.PathLike)):
        runs = [runs]
    manifest = _native.export(
        [os.fspath(r) for r in runs],
        os.fspath(out),
        append,
        run_name,
        None if taxonomy_config is None else os.fspath(taxonomy_config),
        jobs,
    )
    return json.loads(manifest)


def open_dataset(path: PathLike, table: str = "steps", *, lazy: str = "pyarrow") -> Any:
    """Opens a table of an exported dataset: ``steps`` or ``episodes``.

    Returns a ``pyarrow.dataset.Dataset`` (hive-partitioned by ``run``), or
    with ``lazy="polars"`` a ``polars.LazyFrame`` (needs Polars installed).
    """
    if table not in ("steps", "episodes"):
        raise ValueError(f"table must be 'steps' or 'episodes', not {table!r}")
    root = os.fspath(path)
    if not os.path.isfile(os.path.join(root, "dataset.json")):
        raise CleartraceError(f"{root}: not a cleartrace dataset (no dataset.json)")
    where = os.path.join(root, table)
    if lazy == "polars":
        try:
            import polars as pl
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("open_dataset(lazy='polars') needs Polars: pip install polars") from e
        return pl.scan_parquet(os.path.join(where, "**", "*.parquet"), hive_partitioning=True)
    if lazy != "pyarrow":
        raise ValueError(f"lazy must be 'pyarrow' or 'polars', not {lazy!r}")
    import pyarrow.dataset as ds

    return ds.dataset(where, format="parquet", partitioning="hive")


def replay(path: PathLike, mode: str = "strict", *, out: Optional[PathLike] = None) -> ReplayResult:
    """``cleartrace replay FILE``: re-executes a simulated episode against its
    recorded replies (``mode``: ``strict``, ``sequential`` or ``actions``)
    and names the first divergence, or re-runs a real or ingested episode's
    actions in the simulation for a step-by-step sim-to-real comparison.
    ``out`` is the directory for the replayed episode (a temporary one if None)."""
    r = _native.replay(os.fspath(path), mode, None if out is None else os.fspath(out))
    return ReplayResult._from(json.loads(r))
