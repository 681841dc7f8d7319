"""A Rerun recording of a demo episode, read back with rerun.chunk.RrdReader."""

from collections import defaultdict

import numpy as np
import pytest

from focal_prep.config import load_run_config
from focal_prep.inspect import write_recording
from focal_prep.release import ReleaseReader


def read_rrd(path):
    from rerun.chunk import RrdReader

    by_entity = defaultdict(list)
    for ch in RrdReader(str(path)).stream():
        by_entity[ch.entity_path].append(ch.to_record_batch())
    return by_entity


def column(batches, name):
    out = []
    for rb in batches:
        if name in rb.schema.names:
            out += rb.column(rb.schema.names.index(name)).to_pylist()
    return out


def frames_of(batches):
    return column(batches, "frame")


def test_recording_matches_the_release(demo_release, tmp_path):
    cfg_path, rel = demo_release
    cfg = load_run_config(cfg_path)
    out = tmp_path / "ep0.rrd"
    write_recording(cfg, [0], out, scope="subtask", release=rel)
    data = read_rrd(out)
    reader = ReleaseReader(rel, scopes=("subtask",), raw=True)
    T = reader.episode(0)["length"]
    ents = ["bowl", "drawer", "plate"]
    for v in ("image", "wrist_image"):
        assert sorted(frames_of(data[f"/episode_0/{v}/image"])) == list(range(T))
        for e in ents:
            assert len(frames_of(data[f"/episode_0/{v}/masks/{e}"])) == T
        fmt = column(data[f"/episode_0/{v}/masks/bowl"], "SegmentationImage:format")[0][0]
        assert (fmt["width"], fmt["height"]) == (64, 64)
    # mask class ids: the bowl's id from the annotation context, on the bowl's pixels
    ctx = column(data["/episode_0"], "AnnotationContext:context")[0][0]
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in ctx}
    assert labels == {1: "bowl", 2: "drawer", 3: "plate", 255: "relevance (subtask)"}
    buf = column(data["/episode_0/image/masks/bowl"], "SegmentationImage:buffer")[0][0]
    assert set(np.unique(np.array(buf, np.uint8))) <= {0, 1} and 1 in buf
    # coverage grids sum to the stored per-view mask mass; target bars equal the release rows
    for b_name, view, grid_shape in (("vggt", "image", [37, 37]), ("track4world", "image", [45, 45])):
        tens = column(data[f"/episode_0/grids/image/{b_name}"], "Tensor:data")
        frames = frames_of(data[f"/episode_0/grids/image/{b_name}"])
        assert len(tens) == T
        t = frames.index(5)
        assert tens[t][0]["shape"] == grid_shape and tens[t][0]["names"] == ["row", "col"]
        mass = float(np.sum(tens[t][0]["buffer"], dtype=np.float64))
        import pyarrow.parquet as pq

        tbl = pq.read_table(rel / "rows.parquet").to_pydict()
        i = reader.position(0, 5)
        stored = tbl["geometry_view_mass_subtask"][i][0] if b_name == "vggt" else tbl["motion_mass_subtask"][i]
        assert mass == pytest.approx(stored, rel=1e-5)
    bars = column(data["/episode_0/targets/geometry_subtask"], "BarChart:values")
    frames = frames_of(data["/episode_0/targets/geometry_subtask"])
    assert len(bars) == T
    vals = np.array(bars[frames.index(5)][0]["buffer"], np.float32)
    assert np.array_equal(vals, reader.get(0, 5)["geometry_subtask"])
    valid = column(data["/episode_0/valid/motion_subtask"], "Scalars:scalars")
    assert len(valid) == T and valid[-1] == [0.0]  # the last H frames have no complete clip
    texts = [x[0] for x in column(data["/episode_0/log/subtask"], "TextLog:text")]
    assert texts[0].startswith("subtask 0: pick up the bowl") and len(texts) == 3
    prov = [x[0] for x in column(data["/episode_0/log/provenance"], "TextLog:text")]
    assert any(p.startswith("annotator:") for p in prov) and any(p.startswith("mask QA image/bowl") for p in prov)


def test_work_in_progress_and_several_episodes(demo_release, tmp_path):
    cfg_path, _ = demo_release
    cfg = load_run_config(cfg_path)
    out = tmp_path / "both.rrd"
    summary = write_recording(cfg, [0, 1], out, scope="task")
    data = read_rrd(out)
    assert set(summary["episodes"]) == {0, 1}
    assert "/episode_1/image/masks/cube" in data and "/episode_0/targets/motion_task" in data


def test_ground_truth_beside_the_annotators_boundaries(demo_release, tmp_path):
    import json

    cfg_path, _ = demo_release
    cfg = load_run_config(cfg_path)
    gt = json.loads(cfg.path(cfg.stages.annotate.path).read_text())
    gt["episodes"]["0"][1]["start"] += 3  # a "ground truth" 3 frames later than the annotation
    gt_path = tmp_path / "gt.json"
    gt_path.write_text(json.dumps(gt))
    out = tmp_path / "gt.rrd"
    write_recording(cfg, [0], out, scope="subtask", ground_truth=gt_path)
    data = read_rrd(out)
    assert "/episode_0/subtask_index_ground_truth" in data
    texts = [t for rb in data["/episode_0/log/provenance"] for c in rb.schema.names if "text" in c.lower()
             for t in rb.column(rb.schema.names.index(c)).to_pylist() if "ground truth" in str(t)]
    assert texts and "error (frames) [-3" in str(texts[0])


def test_a_run_up_to_masks_only(demo_copy, tmp_path):
    """Teachers not run yet: pool is pending on them (no fingerprint), and the recording has
    images, masks and boundaries without targets instead of failing."""
    from focal_prep.engine import build_plan, run_plan

    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="masks", episodes=[1]), progress=False).ok
    out = tmp_path / "ep1.rrd"
    write_recording(cfg, [1], out)
    data = read_rrd(out)
    assert "/episode_1/image/masks/cube" in data and not any(k.startswith("/episode_1/targets") for k in data)
