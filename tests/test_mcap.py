"""MCAP recordings (ROS 2 and Foxglove protobuf) -> time-aligned LeRobot v3.0."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from focal_prep.config import load_mcap_config
from focal_prep.convert.align import hold, interpolate, make_grid, nearest
from focal_prep.convert.mcap import align_recording, convert_mcap
from focal_prep.errors import DataError
from focal_prep.sources import open_source

from .mcap_writers import FINGER, JOINTS, K, frame_index_of, q, truncate_summary, write_ros2


def config(tmp_path: Path, recordings: Path, **over) -> Path:
    cfg = {
        "recordings": str(recordings), "output": str(tmp_path / "lerobot"), "fps": 10, "task": "pick up the banana",
        "cameras": {"image": {"topic": "/camera/image/compressed", "info_topic": "/camera/camera_info"}},
        "state": {"topic": "/joint_states", "joints": JOINTS},
        "gripper": {"topic": "/joint_states", "joints": [FINGER]},
        "max_staleness_s": 0.03,
    } | over
    p = tmp_path / "convert.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def test_alignment_primitives():
    grid = make_grid(np.array([0.0, 0.11, 0.19, 0.31]), 10, 0.03)
    assert np.allclose(grid, [0, 0.1, 0.2, 0.3])
    j, d = nearest(np.array([0.0, 0.11, 0.19, 0.31]), grid)
    assert j.tolist() == [0, 1, 2, 3] and np.allclose(d, [0, 0.01, 0.01, 0.01])
    v, ok = interpolate(np.array([0.0, 1.0]), np.array([[0.0], [10.0]]), np.array([0.25, 2.0]), 1.0)
    assert v[0, 0] == pytest.approx(2.5) and ok.tolist() == [True, False]
    v, ok, age = hold(np.array([0.0, 1.0]), np.array([[1.0], [2.0]]), np.array([-1.0, 0.5, 5.0]))
    assert v[1:, 0].tolist() == [1.0, 2.0] and ok.tolist() == [False, True, True]


def test_ros2_recording_to_lerobot(tmp_path):
    rec = write_ros2(tmp_path / "rec" / "ep_a.mcap")
    before = rec.read_bytes()
    cfg = load_mcap_config(config(tmp_path, rec.parent))
    res = convert_mcap(cfg)
    assert res["written"] and res["episodes"] == 1
    assert rec.read_bytes() == before  # recordings are never modified
    src = open_source(cfg.path(cfg.output))
    (ep,) = src.episodes()
    assert ep.task == "pick up the banana" and 28 <= ep.length <= 30
    src.check_rows(ep)
    frames = src.frames(ep, "image")
    picked = [frame_index_of(f) for f in frames]
    assert picked == list(range(picked[0], picked[0] + ep.length))  # one camera frame per grid slot, in order
    state = src.column(ep, "observation.state")
    assert state.shape == (ep.length, 8)
    acq = src.column(ep, "acquisition_time").reshape(-1)  # the kept frames' header stamps
    assert np.abs(acq - (1000.0 + np.array(picked) / 10)).max() <= 0.004 + 1e-6  # within the writer's jitter
    assert np.abs(state[:, :7] - q(acq)).max() < 1e-5  # the state at the image's own acquisition instant
    assert np.allclose(src.column(ep, "timestamp").reshape(-1), np.arange(ep.length) / 10)  # LeRobot's timestamps stay i/fps
    assert set(np.round(state[:, 7], 3)) == {0.0, 0.04}  # the gripper is held, not interpolated
    act = src.column(ep, "action")
    assert np.allclose(act[:-1], state[1:], atol=1e-6)
    info = json.loads((cfg.path(cfg.output) / "meta/camera_info.json").read_text())["episodes"][0]
    assert info["camera_info"]["image"]["K"] == K and info["recording"] == "ep_a.mcap"
    assert info["report"]["alignment"]["dropped"] == 0


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_raw_images(tmp_path, encoding):
    rec = write_ros2(tmp_path / "rec" / "raw.mcap", duration=1.0, raw=encoding)
    cfg = load_mcap_config(config(tmp_path, rec, cameras={"image": {"topic": "/camera/image_raw"}}))
    out = align_recording(rec, cfg)
    img = out["frames"].array("image")[3]
    from .mcap_writers import image

    k = frame_index_of(img)
    ref = image(k, 64, 48)
    if encoding == "mono8":
        ref = np.repeat(ref[..., :1], 3, axis=2)
    assert np.array_equal(img, ref)


def test_foxglove_protobuf_images(tmp_path):
    rec = write_ros2(tmp_path / "rec" / "fox.mcap", duration=1.0, protobuf_images=True)
    cfg = load_mcap_config(config(tmp_path, rec, cameras={"image": {"topic": "/camera/image/foxglove", "info_topic": "/camera/calibration"}}))
    out = align_recording(rec, cfg)
    assert out["frames"].array("image").shape[1:] == (48, 64, 3)
    assert out["camera_info"]["image"]["K"] == K and out["camera_info"]["image"]["source_type"] == "foxglove.CameraCalibration"
    assert out["report"]["alignment"]["dropped"] == 0


def test_out_of_log_order_messages(tmp_path):
    rec = write_ros2(tmp_path / "rec" / "shuffled.mcap", shuffle_log_order=True)
    ref = write_ros2(tmp_path / "ref" / "sorted.mcap")
    a = align_recording(rec, load_mcap_config(config(tmp_path, rec)))
    b = align_recording(ref, load_mcap_config(config(tmp_path, ref)))
    assert a["report"]["out_of_order_messages"] > 0
    assert np.array_equal(a["arrays"]["state"], b["arrays"]["state"])
    assert np.array_equal(a["frames"].array("image"), b["frames"].array("image"))


def test_bad_recordings_are_flagged_and_never_stop_the_others(tmp_path):
    d = tmp_path / "rec"
    write_ros2(d / "a_good.mcap")
    write_ros2(d / "b_no_joints.mcap", skip_topics=("/joint_states",))
    write_ros2(d / "c_jump.mcap", clock_jump_at=12)
    write_ros2(d / "d_corrupt.mcap", corrupt_frames=(5,))
    truncate_summary(write_ros2(d / "e_truncated.mcap"), 0.6)
    cfg = load_mcap_config(config(tmp_path, d))
    res = convert_mcap(cfg)
    by = {r["file"]: r for r in res["recordings"]}
    assert by["a_good.mcap"]["status"] == "ok"
    assert by["b_no_joints.mcap"]["status"] == "flagged" and "topics ['/joint_states'] have no messages" in by["b_no_joints.mcap"]["reason"]
    assert "b_no_joints.mcap" in by["b_no_joints.mcap"]["reason"]
    jump = by["c_jump.mcap"]["reason"]
    assert by["c_jump.mcap"]["status"] == "flagged" and "clock jump on topic /camera/image/compressed" in jump and "log time 1001.2" in jump
    corrupt = by["d_corrupt.mcap"]
    assert corrupt["status"] == "ok"
    al = corrupt["report"]["alignment"]
    assert al["dropped"] == 1 and al["undecodable"] == 1 and al["stale"] == 0 and "cannot be decoded" in al["dropped_examples"][0]["why"] and "/camera/image/compressed" in al["dropped_examples"][0]["why"]
    trunc = by["e_truncated.mcap"]
    assert trunc["status"] == "ok" and trunc["report"]["truncated"]
    assert res["episodes"] == 3
    src = open_source(cfg.path(cfg.output))
    assert [e.length for e in src.episodes()][0] == by["a_good.mcap"]["report"]["alignment"]["kept"]


def test_stale_frames_are_dropped_and_counted(tmp_path, monkeypatch):
    rec = write_ros2(tmp_path / "rec" / "gap.mcap", duration=3.0, jitter=0.0)
    cfg = load_mcap_config(config(tmp_path, rec, max_staleness_s=0.03, max_dropped_fraction=0.5))
    # joint states stop 1 s before the end: the last 10 grid frames have no state sample near
    from focal_prep.convert import mcap as M

    real = M.read_recording

    def cut(path, topics, *args):
        st = real(path, topics, *args)
        st.samples["/joint_states"] = [s for s in st.samples["/joint_states"] if s.log_time < 1002.0]
        return st

    monkeypatch.setattr(M, "read_recording", cut)
    out = align_recording(rec, cfg)
    al = out["report"]["alignment"]
    assert al["stale"] == al["dropped"] >= 9 and al["kept"] + al["dropped"] == al["grid_frames"]
    assert "state: no sample within 0.03s" in al["dropped_examples"][0]["why"]
    cfg = load_mcap_config(config(tmp_path, rec, max_staleness_s=0.03))
    with pytest.raises(DataError, match=r"10 of 30 frames dropped \(max_dropped_fraction 0.2\)"):
        align_recording(rec, cfg)


def test_zero_header_stamps_fall_back_to_log_time(tmp_path):
    rec = write_ros2(tmp_path / "rec" / "z.mcap", duration=1.0, zero_stamps=True)
    out = align_recording(rec, load_mcap_config(config(tmp_path, rec, max_staleness_s=0.06)))
    assert out["report"]["clock_fallbacks"]["/camera/image/compressed"] == 10


def test_reconverting_only_touches_new_or_changed(tmp_path):
    d = tmp_path / "rec"
    write_ros2(d / "a.mcap", seed=1)
    cfg = load_mcap_config(config(tmp_path, d))
    assert convert_mcap(cfg)["converted"] == 1
    again = convert_mcap(cfg)
    assert again == again | {"written": False, "converted": 0, "reused": 1}
    write_ros2(d / "b.mcap", seed=2)
    r = convert_mcap(cfg)
    assert r["written"] and r["converted"] == 1 and r["reused"] == 1 and r["episodes"] == 2
    write_ros2(d / "a.mcap", seed=3)  # changed content
    r = convert_mcap(cfg)
    assert r["converted"] == 1 and r["reused"] == 1


@pytest.mark.parametrize("jitter", [0.001, 0.005])
def test_state_is_sampled_at_each_frames_acquisition_stamp(tmp_path, jitter):
    rec = write_ros2(tmp_path / "rec" / "j.mcap", duration=3.0, jitter=jitter, seed=4)
    out = align_recording(rec, load_mcap_config(config(tmp_path, rec)))
    a, rep = out["arrays"], out["report"]
    acq, grid = a["acquisition_time"], rep["grid_t0"] + a["grid_time"]
    assert 0 < np.abs(acq - grid).max() <= 2 * jitter + 1e-6
    err = np.abs(a["state"][:, :7] - q(acq)).max()
    assert err < 1e-5  # interpolation error only (100 Hz joints, 0.7 rad/s)
    grid_err = np.abs(a["state"][:, :7] - q(grid)).max()
    assert rep["state_grid_vs_stamp"]["max"] == pytest.approx(grid_err, rel=0.05, abs=1e-5) and grid_err > 10 * err
    assert rep["acquisition_minus_grid_s"]["max"] == pytest.approx(np.abs(acq - grid).max())
    sig = rep["signals"]
    assert set(sig) == {"state", "gripper"} and sig["gripper"]["kind"] == "held" and sig["state"]["kind"] == "continuous"
    assert sig["state"]["sample_gap_s"]["max"] <= 0.005 + 1e-9 and sig["gripper"]["stale"] == 0


def test_gripper_and_clock_fallbacks_are_counted_per_signal(tmp_path):
    rec = write_ros2(tmp_path / "rec" / "z.mcap", duration=1.0, zero_stamps=True)
    rep = align_recording(rec, load_mcap_config(config(tmp_path, rec, max_staleness_s=0.06,
                                                       gripper={"topic": "/joint_states", "joints": [FINGER]})))["report"]
    assert rep["clock_fallbacks"]["/camera/image/compressed"] == 10
    assert rep["signals"]["gripper"]["clock_fallbacks"] == 0 and rep["signals"]["state"]["clock_fallbacks"] == 0


@pytest.mark.parametrize("first,last", [(0.002, -0.002), (-0.002, 0.002), (0.004, -0.004), (0.0, -0.0045)])
def test_grid_end_keeps_the_last_frame_under_jitter(tmp_path, first, last):
    """200 frames over 20 s at 10 Hz: whatever the sub-tolerance jitter of the first and last
    frames, 200 frames are kept (the plain floor rule keeps 199 whenever the last frame comes early)."""
    rec = write_ros2(tmp_path / "rec" / "end.mcap", duration=20.0, size=(32, 24), jitter=0.001, frame_offsets={0: first, -1: last}, seed=2)
    out = align_recording(rec, load_mcap_config(config(tmp_path, rec)))
    al = out["report"]["alignment"]
    assert al["grid_frames"] == al["kept"] == 200 and al["duplicated"] == 0
    span = out["arrays"]["acquisition_time"][-1] - out["arrays"]["acquisition_time"][0]
    if last < first:
        assert int(np.floor(span * 10 + 1e-6)) + 1 == 199  # the old rule would have lost the 200th frame
    assert make_grid(np.array([0.0, 0.1, 0.2, 0.24]), 10, 0.03).tolist() == pytest.approx([0.0, 0.1, 0.2])  # 40 ms short: no slot 3
    assert len(make_grid(np.array([0.0, 0.1, 0.2, 0.28]), 10, 0.03)) == 4  # within tolerance of slot 3


def test_multi_camera_skew_per_frame_is_reported_and_flagged(tmp_path):
    rec = write_ros2(tmp_path / "rec" / "two.mcap", duration=2.0, jitter=0.0, wrist={5: 0.025, 6: -0.03, 12: 0.08})
    cams = {"image": {"topic": "/camera/image/compressed"}, "wrist": {"topic": "/wrist/image/compressed"}}
    out = align_recording(rec, load_mcap_config(config(tmp_path, rec, cameras=cams, max_staleness_s=0.05, max_camera_skew_s=0.02)))
    rep = out["report"]
    al, skew = rep["alignment"], rep["camera_skew"]
    assert al["dropped"] == 1 and "wrist: no frame within 0.05s" in al["dropped_examples"][0]["why"]  # 80 ms off: beyond staleness
    per = np.array(skew["per_frame_s"]["wrist"])
    assert len(per) == al["kept"] == 19 and skew["reference"] == "image"
    assert per[5] == pytest.approx(0.025, abs=1e-6) and per[6] == pytest.approx(-0.03, abs=1e-6)
    assert skew["flagged_frames"] == [5, 6] and skew["max_s"] == pytest.approx(0.03, abs=1e-6)
    assert np.abs(np.delete(per, [5, 6])).max() < 1e-6
    picked = [frame_index_of(f) for f in out["frames"].array("wrist")]
    assert picked == [k for k in range(20) if k != 12]  # the wrist frame of the same instant


def test_third_party_output_goes_to_a_log_file_unless_verbose(tmp_path, capfd):
    import logging

    from focal_prep.cli import _setup_logging, main

    rec = write_ros2(tmp_path / "rec" / "a.mcap", duration=1.0)
    cfg = config(tmp_path, rec.parent)
    assert main(["convert", "mcap", str(cfg)]) == 0
    out, err = capfd.readouterr()
    assert "Svt[" not in out + err and "a.mcap: 10 frames" in out  # the encoder's chatter is not on the terminal
    assert "Svt[" in (tmp_path / "lerobot.aligned" / "convert.log").read_text()  # but in the log beside the output
    assert main(["-q", "convert", "mcap", str(cfg)]) == 0  # unchanged: only the final summary
    out, err = capfd.readouterr()
    assert out.strip().splitlines() == [f"{tmp_path / 'lerobot'}: 1 episodes (unchanged; 0 recordings converted, 1 reused)"] and err == ""
    cfg_v = config(tmp_path, rec.parent, output=str(tmp_path / "lerobot_v"))
    assert main(["-v", "convert", "mcap", str(cfg_v)]) == 0
    assert "Svt[" in capfd.readouterr().err  # -v shows it
    # lerobot's torchcodec warning: dropped unless -v
    tc = logging.getLogger("lerobot.utils.import_utils")
    seen = []
    h = logging.Handler()
    h.emit = seen.append  # type: ignore[method-assign]
    tc.addHandler(h)
    try:
        _setup_logging(0)
        tc.warning("Could not load libtorchcodec. Likely causes: ...")
        tc.warning("something else")
        _setup_logging(1)
        tc.warning("Could not load libtorchcodec. Likely causes: ...")
    finally:
        tc.removeHandler(h)
        _setup_logging(0)
    assert [r.getMessage()[:14] for r in seen] == ["something else", "Could not load"]


@pytest.mark.parametrize("fps", [7.5, 0.4, 0])
def test_an_fps_lerobot_cannot_store_is_refused_before_any_recording_is_read(tmp_path, monkeypatch, fps):
    """LeRobot 0.6 stores an integer fps (info.json, the videos' rate, timestamps i/fps): 7.5 was
    rounded to 8 there (a 6.7 % time warp), 0.4 crashed after decoding everything."""
    from focal_prep.cli import main
    from focal_prep.convert import mcap as M
    from focal_prep.errors import ConfigError

    rec = write_ros2(tmp_path / "rec" / "a.mcap", duration=1.0)
    monkeypatch.setattr(M, "_read_streams", lambda *a, **k: pytest.fail("a recording was read"))
    with pytest.raises(ConfigError, match=rf"fps: .*fps {fps} cannot be stored: LeRobot 0.6 datasets have an integer frame rate"):
        load_mcap_config(config(tmp_path, rec, fps=fps))
    assert main(["convert", "mcap", str(config(tmp_path, rec, fps=fps))]) == 2
    assert not (tmp_path / "lerobot").exists() and not (tmp_path / "lerobot.aligned").exists()
    assert load_mcap_config(config(tmp_path, rec, fps=15.0)).fps == 15  # a whole number written as a float is that integer


def test_frames_are_stored_as_recorded_and_read_one_at_a_time(tmp_path):
    """The second read copies each picked frame's JPEG bytes (not decoded pixels) to the store,
    once per message even when two slots pick it; the writer decodes them one frame at a time."""
    from focal_prep.convert.frames import COMPRESSED

    rec = write_ros2(tmp_path / "rec" / "a.mcap", duration=2.0, jitter=0.0)
    out = align_recording(rec, load_mcap_config(config(tmp_path, rec)), frames_path=tmp_path / "a.frames")
    fr, a = out["frames"], out["arrays"]
    n = len(a["state"])
    assert len(fr) == n and set(a["frames|image|kind"].tolist()) == {COMPRESSED}
    sizes = dict(zip(a["frames|image|offset"].tolist(), a["frames|image|length"].tolist()))
    assert (tmp_path / "a.frames").stat().st_size == sum(sizes.values())  # each message once
    assert (tmp_path / "a.frames").stat().st_size < n * 48 * 64 * 3  # compressed, not pixels
    picked = [frame_index_of(f["image"]) for f in fr.iter(["image"])]
    assert picked == list(range(picked[0], picked[0] + n))
