"""The cleartrace Python package, used as a Python user would: record step by
step from dicts and numpy arrays, read back bit for bit, survive SIGKILL,
export and open the dataset with pyarrow, replay a golden episode."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import cleartrace as ct

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "fixtures" / "episodes"
EXAMPLE = ROOT / "examples" / "record_loop.py"

SCENE = {
    "benchmark": "clutter-bench",
    "scene_id": "pytest-mug-l1-00",
    "target": {"name": "mug", "object_id": "025_mug", "pose": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.3}},
    "obstacles": [{"name": "apple", "object_id": "013_apple", "pose": {"x_m": 0.08, "y_m": 0.0, "yaw_rad": 0.0}}],
    "level": 1,
    "scene_index": 0,
}
CAMERA = {
    "frame_id": "camera", "width": 24, "height": 16, "fx": 20.0, "fy": 20.0, "cx": 12.0, "cy": 8.0,
    "world_from_camera": {"translation_m": [0.5, 0.0, 0.4], "rotation_xyzw": [0.0, 0.0, 0.0, 1.0]},
}


def pose(x, y, z):
    return {"translation_m": [x, y, z], "rotation_xyzw": [0.0, 0.0, 0.0, 1.0]}


def header(episode_id="pytest/0001"):
    return {"episode_id": episode_id, "source": "real", "scene": SCENE}


def awkward_floats(rng, shape):
    """Values that a text round trip gets wrong if it is not exact."""
    a = rng.standard_normal(shape)
    flat = a.reshape(-1)
    specials = [0.1, 1 / 3, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, 123456789.12345678]
    flat[: len(specials)] = specials[: flat.size]
    return a


def make_step(k, rng, n=40, image=None, contacts=True):
    traj = ct.Trajectory(
        control_rate_hz=60.0,
        t_ns=(k * 1_000_000_000 + np.arange(1, n + 1) * 16_666_667).astype(np.uint64),
        q_rad=awkward_floats(rng, (n, 19)),
        world_from_tcp=awkward_floats(rng, (n, 7)),
        world_from_target=np.column_stack([rng.uniform(-0.1, 0.1, (n, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))]),
        finger_contacts=rng.integers(0, 5, n).astype(np.uint32),
        digest=rng.integers(0, 2**63, n, dtype=np.uint64),
        obstacle_names=["apple"],
        obstacle_pose_index=np.array([0, 6, 12]),
        obstacle_poses=rng.standard_normal((3, 1, 7)),
    )
    if contacts:
        traj.contact_sample = np.array([2, 2, 9])
        traj.contact_object = np.array([0, 0, 0])
        traj.contact_link = np.array([0, 1, 0])
        traj.contact_force_n = np.array([1.25, 0.5, 3.0])
        traj.contact_objects = ["apple"]
        traj.contact_links = ["index_distal", "palm"]
    if image is None:
        image = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    grasp = k == 2
    return {
        "step": k,
        "t_ns": k * 1_000_000_000,
        "t_end_ns": k * 1_000_000_000 + (n + 1) * 16_666_667,
        "image": image,
        "camera": CAMERA,
        "objects": [
            {"name": "mug", "object_id": "025_mug", "role": "target", "world_from_object": pose(0.0, 0.0, 0.04)},
            {"name": "apple", "object_id": "013_apple", "role": "obstacle", "world_from_object": pose(0.08, 0.0, 0.037)},
        ],
        "prompt": {
            "template_version": "pytest-v1",
            "messages": [
                {"role": "system", "content": "You are a careful robot manipulation planner."},
                {"role": "user", "content": [
                    {"type": "image_url", "image_sha256": "", "media_type": "image/png"},
                    {"type": "text", "text": f"step {k}: the target is the mug"},
                ]},
            ],
        },
        "vlm": {"source": "live", "request": {"model": "m", "temperature": 0.0},
                "raw_reply": '{"action": "grasp", "args": {}}' if grasp else '{"action": "push", "args": {"side": "right", "dist_m": 0.05}}',
                "latency_s": 0.25},
        "action": {"action": "grasp", "args": {}} if grasp else {"action": "push", "args": {"side": "right", "dist_m": 0.05}},
        "reason": "python",
        "trajectory": traj,
        "feedback": {"action": "grasp" if grasp else "push", "success": True, "error": None, "message": "ok"},
        "target_lift_m": 0.0,
    }


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype.itemsize == b.dtype.itemsize and a.tobytes() == b.tobytes()


def cli(*args, **kw):
    """The `cleartrace` console script installed with the package."""
    exe = shutil.which("cleartrace", path=os.path.dirname(sys.executable))
    assert exe, "the cleartrace console script is not installed beside this Python"
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, **kw)


def test_record_read_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(7)
    png = ct.read_episode(next(GOLDEN.glob("*.mcap"))).steps[0].image.data
    steps = [make_step(0, rng), make_step(1, rng, image=png), make_step(2, rng, contacts=False)]
    out = tmp_path / "ep.mcap"
    with ct.Recorder(out, header=header()) as rec:
        for s in steps:
            rec.write_step(s)
        summary = rec.finish(success=False, termination="ended", message="done")
    assert summary["steps"] == 3 and out.stat().st_size == summary["bytes"]

    ep = ct.read_episode(out)
    assert ep.damage is None and ep.problems == []
    assert ep.episode_id == "pytest/0001" and ep.header["source"] == "real"
    assert ep.outcome["termination"] == "ended" and ep.outcome["steps"] == 3
    for want, got in zip(steps, ep.steps):
        w, g = want["trajectory"], got.trajectory
        for name in ("t_ns", "q_rad", "world_from_tcp", "world_from_target", "finger_contacts", "digest",
                     "obstacle_pose_index", "obstacle_poses"):
            assert same_bits(np.asarray(getattr(w, name)).astype(getattr(g, name).dtype), getattr(g, name)), name
        assert g.obstacle_names == ["apple"]
        if w.contact_sample is not None:
            assert g.contact_sample.tolist() == [2, 2, 9]
            assert [g.contact_links[i] for i in g.contact_link] == ["index_distal", "palm", "index_distal"]
            assert same_bits(w.contact_force_n, g.contact_force_n)
        else:
            assert len(g.contact_sample) == 0
        assert got.action_name == want["action"]["action"]
        # The prompt's image part was filled with this step's image.
        assert got.prompt["messages"][1]["content"][0]["image_sha256"] == got.observation["image"]["sha256"]
        assert got.vlm["cache_key"] and len(got.vlm["cache_key"]) == 64
    # -0.0 and the subnormal survive.
    assert np.signbit(ep.steps[0].trajectory.q_rad.reshape(-1)[2])
    assert ep.steps[0].trajectory.q_rad.reshape(-1)[3] == 5e-324
    # Image bytes: given PNG bytes are stored as they are, arrays are encoded losslessly.
    assert ep.steps[1].image.data == png
    assert np.array_equal(ep.steps[0].image.to_numpy(), steps[0]["image"])
    # Arrays handed out are the caller's to change.
    ep.steps[0].trajectory.q_rad[0, 0] = 1.0

    (report,) = ct.validate(out)
    assert report["valid"], report["problems"]
    (info,) = ct.inspect(out)
    assert info["steps"][2]["action"] == "grasp()" and info["outcome"]["message"] == "done"


def test_samples_as_dicts_and_defaults(tmp_path):
    """The JSON Lines form of a trajectory works too, and the outcome's
    counts and times default to what was recorded."""
    rng = np.random.default_rng(1)
    s = make_step(0, rng)
    traj = s.pop("trajectory")
    s["control_rate_hz"] = 60.0
    s["samples"] = [
        {"t_ns": int(traj.t_ns[i]), "q_rad": traj.q_rad[i].tolist(),
         "world_from_tcp": {"translation_m": traj.world_from_tcp[i, :3].tolist(), "rotation_xyzw": traj.world_from_tcp[i, 3:].tolist()},
         "world_from_target": {"translation_m": traj.world_from_target[i, :3].tolist(), "rotation_xyzw": traj.world_from_target[i, 3:].tolist()},
         "finger_contacts": 0, "digest": "00000000000000ff"}
        for i in range(len(traj))
    ]
    out = tmp_path / "ep.mcap"
    rec = ct.Recorder(out, header=header())
    rec.write_step(s)
    rec.finish({"success": False})
    ep = ct.read_episode(out)
    assert same_bits(ep.steps[0].trajectory.q_rad, traj.q_rad)
    assert ep.steps[0].trajectory.digest.tolist() == [255] * len(traj)
    assert ep.outcome["steps"] == 1 and ep.outcome["termination"] == "ended"
    assert ep.outcome["episode_time_s"] == pytest.approx(s["t_end_ns"] * 1e-9)


def test_bad_steps_are_refused_and_nothing_is_lost(tmp_path):
    rng = np.random.default_rng(2)
    out = tmp_path / "ep.mcap"
    rec = ct.Recorder(out, header=header())
    rec.write_step(make_step(0, rng))
    bad = make_step(1, rng)
    bad["trajectory"].q_rad[3, 4] = np.nan
    with pytest.raises(ct.CleartraceError, match=r"step 1.*q_rad"):
        rec.write_step(bad)
    with pytest.raises(ct.CleartraceError, match="expected step 1 next"):
        rec.write_step(make_step(2, rng))
    typo = make_step(1, rng)
    typo["feedbak"] = typo.pop("feedback")
    with pytest.raises(ct.CleartraceError, match="feedbak"):
        rec.write_step(typo)
    short = make_step(1, rng)
    short["trajectory"].world_from_tcp = short["trajectory"].world_from_tcp[:-1]
    with pytest.raises(ValueError, match="world_from_tcp"):
        rec.write_step(short)
    rec.write_step(make_step(1, rng))
    rec.finish(success=False)
    ep = ct.read_episode(out)
    assert [s.index for s in ep.steps] == [0, 1]
    assert ct.validate(out)[0]["valid"]
    with pytest.raises(ct.CleartraceError, match="already finished"):
        rec.write_step(make_step(2, rng))


def test_refusals_name_the_step_and_the_field(tmp_path):
    rng = np.random.default_rng(12)
    rec = ct.Recorder(tmp_path / "ep.mcap", header=header())
    rec.write_step(make_step(0, rng))
    missing = make_step(1, rng)
    del missing["feedback"]
    with pytest.raises(ct.CleartraceError) as e:
        rec.write_step(missing)
    msg = str(e.value)
    assert "step 1" in msg and "feedback" in msg and "docs/PYTHON.md" in msg, msg
    assert "line 1 column" not in msg, msg
    # A renderer's floats in [0, 1]: refused, not recorded black.
    grey = make_step(1, rng, image=np.full((16, 24, 3), 0.8, dtype=np.float32))
    with pytest.raises(ValueError, match=r"step 1: field `image`: the array has dtype float32, expected uint8"):
        rec.write_step(grey)
    with pytest.raises(ValueError, match=r"step 1: field `image`: str is not"):
        rec.write_step(make_step(1, rng, image="frame.png"))
    with pytest.raises(ValueError, match=r"step 1: field `depth`: the array has dtype int64"):
        rec.write_step({**make_step(1, rng), "depth": np.zeros((16, 24), dtype=np.int64)})
    # Nothing of the refused steps was written; the next one goes on.
    rec.write_step(make_step(1, rng))
    rec.finish(success=False)
    assert [s.index for s in ct.read_episode(tmp_path / "ep.mcap").steps] == [0, 1]


def test_a_step_without_camera_image_or_poses_is_recorded_as_absent(tmp_path):
    """A robot or tool that has no camera: the parts it did not see are
    listed as absent, never filled with a blank that reads as measured."""
    rng = np.random.default_rng(13)
    out = tmp_path / "ep.mcap"
    rec = ct.Recorder(out, header=header())
    blind = make_step(0, rng)
    for k in ("image", "camera", "objects"):
        del blind[k]
    blind["prompt"]["messages"] = blind["prompt"]["messages"][:1]
    rec.write_step(blind)
    rec.write_step({**make_step(1, rng), "image": None})
    rec.finish(success=False)
    report = ct.validate(out)[0]
    assert report["valid"], report
    ep = ct.read_episode(out)
    assert ep.steps[0].observation["absent"] == ["object_poses", "camera", "image"]
    assert ep.steps[0].observation["objects"] == []
    assert ep.steps[0].image.data == b""
    assert ep.steps[1].observation["absent"] == ["image"]
    assert ep.steps[1].observation["camera"] == CAMERA
    # The MCAP has no camera message for either step.
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages()]
    assert "/camera/rgb" not in topics


def test_exception_in_with_block_leaves_a_valid_file(tmp_path):
    rng = np.random.default_rng(3)
    out = tmp_path / "ep.mcap"
    with pytest.raises(RuntimeError):
        with ct.Recorder(out, header=header()) as rec:
            rec.write_step(make_step(0, rng))
            rec.write_step(make_step(1, rng))
            raise RuntimeError("camera unplugged")
    (report,) = ct.validate(out)
    assert report["valid"], report["problems"]
    ep = ct.read_episode(out)
    assert len(ep.steps) == 2
    assert ep.outcome["termination"] == "interrupted"
    assert "RuntimeError: camera unplugged" in ep.outcome["message"]


WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    import cleartrace as ct
    from test_api import make_step, header
    rng = np.random.default_rng(4)
    rec = ct.Recorder(sys.argv[1], header=header())
    for k in range(1000):
        rec.write_step(make_step(k, rng))
        print(k, flush=True)
        time.sleep(0.01)
    """
)


def test_sigkill_while_recording_is_recovered(tmp_path):
    out = tmp_path / "killed.mcap"
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(tests=str(Path(__file__).parent)))
    p = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE, text=True)
    flushed = -1
    for line in p.stdout:
        flushed = int(line)
        if flushed >= 4:
            break
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL
    # Every step reported written is on disk.
    ep = ct.read_episode(out)
    assert ep.damage is not None
    assert len(ep.steps) >= flushed + 1
    fixed = tmp_path / "fixed.mcap"
    r = cli("recover", out, "-o", fixed)
    assert r.returncode in (0, 3), r.stderr
    assert ct.validate(fixed)[0]["valid"]
    assert len(ct.read_episode(fixed).steps) >= flushed + 1


THREADS = textwrap.dedent(
    """
    import sys, threading
    import numpy as np
    sys.path.insert(0, {tests!r})
    import cleartrace as ct
    from test_api import make_step, header
    rng = np.random.default_rng(5)
    steps = [make_step(k, rng) for k in range(30)]
    rec = ct.Recorder(sys.argv[1], header=header(), durability="none")
    stop, seen = threading.Event(), []
    def poll():
        while not stop.is_set():
            seen.append(rec.steps_written)
    t = threading.Thread(target=poll)
    t.start()
    for s in steps:
        rec.write_step(s)
    stop.set()
    t.join()
    rec.finish(success=False)
    assert seen == sorted(seen), seen
    print(len(ct.read_episode(sys.argv[1]).steps))
    """
)


def test_recorder_used_from_two_threads(tmp_path):
    """One thread writes while another asks how far it got: neither waits
    for the other forever (the native calls release the interpreter)."""
    script = tmp_path / "threads.py"
    script.write_text(THREADS.format(tests=str(Path(__file__).parent)))
    r = subprocess.run([sys.executable, str(script), str(tmp_path / "ep.mcap")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "30"


def test_export_and_open_with_pyarrow(tmp_path, capfd):
    run = tmp_path / "run"
    run.mkdir()
    golden = sorted(GOLDEN.glob("*.mcap"))[:4]
    for f in golden:
        shutil.copy(f, run / f.name)
    manifest = ct.export(run, tmp_path / "ds")
    assert manifest["runs"][0]["episodes"] == 4
    # A library call returns its result and prints nothing: no progress
    # bar, no summary line (the command line does that).
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)
    episodes = ct.open_dataset(tmp_path / "ds", "episodes").to_table()
    assert episodes.num_rows == 4 and "run" in episodes.column_names
    steps = ct.open_dataset(tmp_path / "ds", "steps").to_table()
    assert steps.num_rows == sum(len(ct.read_episode(f).steps) for f in golden)
    try:
        import polars  # noqa: F401
    except ImportError:
        return
    lf = ct.open_dataset(tmp_path / "ds", "episodes", lazy="polars")
    assert lf.collect().height == 4


def test_replay_golden_episode_is_identical():
    f = sorted(GOLDEN.glob("*-full.mcap"))[0]
    r = ct.replay(f)
    assert r.kind == "replay" and r.identical and r.exit_code == 0, r


def test_errors_carry_the_command_lines_message(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(ct.CleartraceError) as e:
        ct.read_episode(junk)
    assert str(junk) in str(e.value)
    (info,) = ct.inspect(junk)
    (printed,) = json.loads(cli("inspect", "--json", junk).stdout)
    assert info["error"] == printed["error"]
    with pytest.raises(ct.CleartraceError, match="episode_id is required"):
        ct.Recorder(tmp_path / "x.mcap", header={"source": "real"})
    with pytest.raises(ct.CleartraceError, match="unknown replay mode"):
        ct.replay(sorted(GOLDEN.glob("*.mcap"))[0], mode="fast")


def test_validate_warns_about_objects_the_simulation_cannot_replay(tmp_path):
    h = header()
    h["scene"] = dict(SCENE, obstacles=[{"name": "banana", "object_id": "011_banana",
                                         "pose": {"x_m": 0.08, "y_m": 0.0, "yaw_rad": 0.0}}])
    out = tmp_path / "ep.mcap"
    with ct.Recorder(out, header=h) as rec:
        rec.write_step(make_step(0, np.random.default_rng(6)))
        rec.finish(success=False)
    (report,) = ct.validate(out)
    assert report["valid"]
    assert any(w.startswith("[objects]") and "banana" in w for w in report["warnings"]), report["warnings"]
    (printed,) = json.loads(cli("validate", "--json", out).stdout)
    assert printed["warnings"] == report["warnings"]


def test_console_script_is_the_command_line():
    r = cli("--version")
    assert r.returncode == 0 and r.stdout.startswith("cleartrace ")
    assert cli("validate", "does-not-exist.mcap").returncode == 2


def test_example_loop_records_a_valid_replayable_episode(tmp_path):
    out = tmp_path / "loop.mcap"
    subprocess.run([sys.executable, str(EXAMPLE), str(out)], check=True, capture_output=True)
    assert cli("validate", out).returncode == 0
    r = ct.replay(out, out=tmp_path / "replayed")
    assert r.kind == "sim_to_real" and len(r.steps) == 2
    assert cli("replay", out, "--out", tmp_path / "replayed").returncode in (0, 1)
