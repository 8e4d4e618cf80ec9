"""The typed objects of the Python API: episodes, steps, images and
trajectories whose control-rate data are numpy arrays."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from . import _native

#: Columns of a pose array: position (m) then unit quaternion (x, y, z, w).
POSE_COLUMNS = ("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw")


def _array(buf: Any, dtype: str, shape: tuple) -> np.ndarray:
    """A writable array over a bytearray from the native module (no copy)."""
    a = np.frombuffer(buf, dtype=dtype)
    return a.reshape(shape)


@dataclass
class Trajectory:
    """The control-rate trajectory of one step's skill, one row per sample.

    Poses are ``(N, 7)`` arrays of ``x, y, z, qx, qy, qz, qw`` (metres, unit
    quaternion) in the world frame. Obstacle poses are recorded at 10 Hz of
    episode time: ``obstacle_poses[k]`` is at sample ``obstacle_pose_index[k]``,
    one row per name in ``obstacle_names`` (NaN where an obstacle has no pose).
    Contacts are one row per (sample, object, robot link): the object and link
    are indices into ``contact_objects`` and ``contact_links``.
    """

    control_rate_hz: float
    t_ns: np.ndarray
    q_rad: np.ndarray
    world_from_tcp: np.ndarray
    world_from_target: np.ndarray
    finger_contacts: Optional[np.ndarray] = None
    digest: Optional[np.ndarray] = None
    geograsp: Optional[np.ndarray] = None
    obstacle_names: List[str] = field(default_factory=list)
    obstacle_pose_index: Optional[np.ndarray] = None
    obstacle_poses: Optional[np.ndarray] = None
    contact_sample: Optional[np.ndarray] = None
    contact_object: Optional[np.ndarray] = None
    contact_link: Optional[np.ndarray] = None
    contact_force_n: Optional[np.ndarray] = None
    contact_objects: List[str] = field(default_factory=list)
    contact_links: List[str] = field(default_factory=list)
    #: Digest after the last tick (read from a file; computed when writing).
    final_digest: Optional[str] = None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        """Sample times in seconds of episode time."""
        return self.t_ns.astype(np.float64) * 1e-9

    def _columns(self) -> Dict[str, Any]:
        """The buffers `_native.Recorder.write_step` takes."""
        t = np.ascontiguousarray(self.t_ns, dtype="<u8").reshape(-1)
        n = t.shape[0]
        q = np.ascontiguousarray(self.q_rad, dtype="<f8")
        if q.ndim != 2 or q.shape[0] != n:
            raise ValueError(f"trajectory: q_rad must be (N, joints) with N = {n}, got {q.shape}")
        cols: Dict[str, Any] = {"n": n, "joints": int(q.shape[1]), "t_ns": t.tobytes(), "q_rad": q.tobytes()}
        for name in ("world_from_tcp", "world_from_target"):
            a = np.ascontiguousarray(getattr(self, name), dtype="<f8")
            if a.shape != (n, 7):
                raise ValueError(f"trajectory: {name} must be ({n}, 7), got {a.shape}")
            cols[name] = a.tobytes()
        if self.finger_contacts is not None:
            cols["finger_contacts"] = _flat(self.finger_contacts, "<u4", (n,), "finger_contacts")
        if self.digest is not None:
            cols["digest"] = _flat(self.digest, "<u8", (n,), "digest")
        if self.geograsp is not None:
            g = np.ascontiguousarray(self.geograsp, dtype="<f4")
            if g.ndim != 2 or g.shape[0] != n:
                raise ValueError(f"trajectory: geograsp must be (N, width) with N = {n}, got {g.shape}")
            cols["geograsp"] = g.tobytes()
            cols["geograsp_width"] = int(g.shape[1])
        if self.obstacle_pose_index is not None and len(self.obstacle_pose_index):
            idx = np.ascontiguousarray(self.obstacle_pose_index, dtype="<u8").reshape(-1)
            shape = (idx.shape[0], len(self.obstacle_names), 7)
            cols["obstacle_names"] = list(self.obstacle_names)
            cols["obstacle_pose_index"] = idx.tobytes()
            cols["obstacle_poses"] = _flat(self.obstacle_poses, "<f8", shape, "obstacle_poses")
        if self.contact_sample is not None and len(self.contact_sample):
            at = np.ascontiguousarray(self.contact_sample, dtype="<u8").reshape(-1)
            c = (at.shape[0],)
            cols["contact_sample"] = at.tobytes()
            cols["contact_object"] = _flat(self.contact_object, "<u4", c, "contact_object")
            cols["contact_link"] = _flat(self.contact_link, "<u4", c, "contact_link")
            cols["contact_force_n"] = _flat(self.contact_force_n, "<f8", c, "contact_force_n")
            cols["contact_objects"] = list(self.contact_objects)
            cols["contact_links"] = list(self.contact_links)
        return cols

    @classmethod
    def _from_columns(cls, meta: Mapping[str, Any], c: Mapping[str, Any]) -> "Trajectory":
        n, j = c["n"], c["joints"]
        m = len(c["obstacle_names"])
        k = len(c["obstacle_pose_index"]) // 8
        nc = len(c["contact_sample"]) // 8
        g = c["geograsp_width"]
        return cls(
            control_rate_hz=meta["control_rate_hz"],
            t_ns=_array(c["t_ns"], "<u8", (n,)),
            q_rad=_array(c["q_rad"], "<f8", (n, j)),
            world_from_tcp=_array(c["world_from_tcp"], "<f8", (n, 7)),
            world_from_target=_array(c["world_from_target"], "<f8", (n, 7)),
            finger_contacts=_array(c["finger_contacts"], "<u4", (n,)),
            digest=_array(c["digest"], "<u8", (n,)),
            geograsp=_array(c["geograsp"], "<f4", (n, g)) if g else None,
            obstacle_names=list(c["obstacle_names"]),
            obstacle_pose_index=_array(c["obstacle_pose_index"], "<u8", (k,)),
            obstacle_poses=_array(c["obstacle_poses"], "<f8", (k, m, 7)),
            contact_sample=_array(c["contact_sample"], "<u8", (nc,)),
            contact_object=_array(c["contact_object"], "<u4", (nc,)),
            contact_link=_array(c["contact_link"], "<u4", (nc,)),
            contact_force_n=_array(c["contact_force_n"], "<f8", (nc,)),
            contact_objects=list(c["contact_objects"]),
            contact_links=list(c["contact_links"]),
            final_digest=meta.get("final_digest"),
        )


def _flat(a: Any, dtype: str, shape: tuple, name: str) -> bytes:
    if a is None:
        raise ValueError(f"trajectory: {name} is missing")
    arr = np.ascontiguousarray(a, dtype=dtype)
    if arr.shape != shape:
        raise ValueError(f"trajectory: {name} must be {shape}, got {arr.shape}")
    return arr.tobytes()


@dataclass
class Image:
    """Image bytes as recorded (a PNG or JPEG file, or a raw 32-bit float depth buffer)."""

    format: str
    width: int
    height: int
    data: bytes

    def to_numpy(self) -> np.ndarray:
        """Decoded pixels: ``(H, W, 3)`` uint8 for an RGB PNG, ``(H, W)`` float32 for depth."""
        if self.format == "32fc1":
            return np.frombuffer(self.data, dtype="<f4").reshape(self.height, self.width)
        if self.format != "png":
            raise ValueError(f"decoding {self.format} images needs an image library (for example Pillow)")
        w, h, ch, px = _native.decode_png(self.data)
        a = np.frombuffer(px, dtype=np.uint8)
        return a.reshape(h, w, ch) if ch > 1 else a.reshape(h, w)


@dataclass
class Step:
    """One planning step: the observation and image, the prompt as sent, the
    VLM exchange, the parsed action, the skill's trajectory and the outcome.
    The parts are the schema types of docs/FORMAT.md as dicts."""

    index: int
    observation: Dict[str, Any]
    image: Image
    depth: Optional[Image]
    prompt: Dict[str, Any]
    vlm: Dict[str, Any]
    action: Dict[str, Any]
    trajectory: Trajectory
    outcome: Dict[str, Any]

    @property
    def success(self) -> bool:
        """Whether the step's skill reported success."""
        return bool(self.outcome["feedback"]["success"])

    @property
    def action_name(self) -> Optional[str]:
        """The parsed action's name (``push``, ``grasp``, ...), or None for an invalid reply."""
        a = self.action.get("action")
        return a["action"] if a else None


@dataclass
class Episode:
    """A whole episode file, read by the Rust reader."""

    path: str
    header: Dict[str, Any]
    steps: List[Step]
    outcome: Optional[Dict[str, Any]]
    #: Why reading stopped before the end of the file (truncated, corrupt), or None.
    damage: Optional[str] = None
    problems: List[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def episode_id(self) -> str:
        return self.header["episode_id"]

    @property
    def success(self) -> Optional[bool]:
        """The recorded verdict; None for an episode without an outcome, or
        whose success nobody could tell (`success` null, format 1.3)."""
        if self.outcome is None or self.outcome.get("success") is None:
            return None
        return bool(self.outcome["success"])


@dataclass
class ReplayResult:
    """What `cleartrace replay` found.

    ``kind`` is ``"replay"`` for a simulated episode re-executed against its
    recorded replies (``verdict`` is ``identical``, ``diverged``, ``error`` or
    ``external``, and ``divergence`` names the first step, tick, message and
    field that differ), or ``"sim_to_real"`` for a real or ingested episode
    whose actions were re-run in the simulation (``steps`` compares them step
    by step). ``exit_code`` is the command line's.
    """

    kind: str
    exit_code: int
    verdict: str
    source: str
    episode_id: str
    divergence: Optional[Dict[str, Any]] = None
    steps: List[Dict[str, Any]] = field(default_factory=list)
    message: Optional[str] = None
    note: Optional[str] = None
    replayed: Optional[str] = None
    raw: Dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def identical(self) -> bool:
        return self.verdict == "identical"

    @classmethod
    def _from(cls, r: Dict[str, Any]) -> "ReplayResult":
        if r["kind"] == "sim_to_real":
            return cls(
                kind="sim_to_real",
                exit_code=r["exit_code"],
                verdict="agree" if r["agree"] else "differs",
                source=r["source"],
                episode_id=r["episode_id"],
                steps=r["steps"],
                replayed=r.get("replayed"),
                raw=r,
            )
        v = dict(r["verdict"])
        name = v.pop("verdict")
        return cls(
            kind="replay",
            exit_code=r["exit_code"],
            verdict=name,
            source=r["source"],
            episode_id=r["episode_id"],
            divergence=v if name == "diverged" else None,
            message=v.get("message"),
            note=r.get("note"),
            replayed=r.get("replayed"),
            raw=r,
        )
