"""Teachers run once per frame (issue 10): the atom cache, the pool stage, per-episode
fingerprints, and one model build per worker process."""

import json

import numpy as np
import pytest

from focal_prep.config import load_run_config
from focal_prep.engine import build_plan, run_plan
from focal_prep.engine.executors import LocalProcessExecutor, SerialExecutor
from focal_prep.math.atoms import atom_codes, entity_bits, frame_atom_coverage, select_atoms, sum_atoms
from focal_prep.math.coverage import patch_coverage, track4world_grid_map, vggt_grid_map
from focal_prep.math.pooling import atom_sums, geometry_target, geometry_target_from_sums, motion_target, motion_target_from_sums

from .atom_units import synthetic_units, time_pool


def blobs(rng, n, h, w):
    """n random overlapping discs and boxes [n, h, w]."""
    yy, xx = np.mgrid[0:h, 0:w]
    out = np.zeros((n, h, w), bool)
    for i in range(n):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(h / 8, h / 3)
        out[i] = ((yy - cy) ** 2 + (xx - cx) ** 2 < r * r) if i % 2 else ((abs(yy - cy) < r) & (abs(xx - cx) < r * 0.7))
    return out


def rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


@pytest.mark.parametrize("h,w,grid", [(96, 128, "crop"), (120, 90, "pad"), (80, 80, "t4w")])
def test_union_from_atoms_equals_direct_pooling_with_overlapping_masks(h, w, grid):
    rng = np.random.default_rng(h + w)
    E, V, D = 6, 2, 64
    gm = vggt_grid_map(h, w, grid) if grid != "t4w" else track4world_grid_map(h, w)
    P = gm.grid[0] * gm.grid[1]
    masks = blobs(rng, E * V, h, w).reshape(V, E, h, w)
    assert (masks.sum(axis=1) > 1).any(), "the test needs overlapping masks"
    F = rng.standard_normal((V, P, D)).astype(np.float32)
    atoms = [frame_atom_coverage(atom_codes(list(masks[v])), gm) for v in range(V)]
    for v in range(V):  # atoms partition the image: their coverages add up to the full image's
        assert np.allclose(atoms[v][1].sum(axis=0), patch_coverage(np.ones((h, w)), gm).reshape(-1), atol=1e-12)
    sums = [atom_sums(F[v], atoms[v][1]) for v in range(V)]
    for subset in ([0], [1, 2], [0, 3, 5], list(range(E)), []):
        bits = entity_bits([f"e{i}" for i in subset], [f"e{i}" for i in range(E)])
        num = np.zeros((1, V, D))
        mass = np.zeros((1, V))
        for v in range(V):
            sel = select_atoms(atoms[v][0], bits)
            num[0, v], mass[0, v] = sums[v][sel].sum(axis=0), atoms[v][1][sel].sum()
        union = masks[:, subset].any(axis=1) if subset else np.zeros((V, h, w), bool)
        wdir = np.stack([patch_coverage(union[v], gm).reshape(-1) for v in range(V)])
        direct = geometry_target(F[None], wdir[None])
        from_atoms = geometry_target_from_sums(num, mass)
        assert np.array_equal(direct["valid"], from_atoms["valid"]) and np.array_equal(direct["view_valid"], from_atoms["view_valid"])
        if subset:
            assert rel(from_atoms["target"], direct["target"]) < 1e-6
            assert np.allclose(from_atoms["view_mass"], direct["view_mass"], rtol=1e-9)
            m_atoms = motion_target_from_sums(num[:, 0], mass[:, 0], np.ones(1, bool))
            m_direct = motion_target(F[0][None], wdir[0][None], np.ones(1, bool))
            assert rel(m_atoms["target"], m_direct["target"]) < 1e-6
        else:
            assert not from_atoms["valid"].any() and np.all(from_atoms["target"] == 0)
    full = select_atoms(atoms[0][0], -1)
    assert full.all()


def test_sum_atoms_groups_by_frame_and_view():
    idx = np.array([0, 0, 1, 3, 3, 3])
    sums = np.arange(12, dtype=np.float32).reshape(6, 2)
    num, mass = sum_atoms(idx, sums, np.ones(6), np.array([1, 0, 1, 1, 1, 0], bool), 4)
    assert num.tolist() == [[0, 1], [4, 5], [0, 0], [14, 16]] and mass.tolist() == [1, 1, 0, 2]


def test_torch_features_are_reduced_where_they_live():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    F = rng.standard_normal((2, 3, 50, 8)).astype(np.float32)
    W = rng.random((2, 3, 4, 50)).astype(np.float32)
    a = atom_sums(torch.from_numpy(F), W)
    b = atom_sums(F, W)
    assert a.dtype == np.float64 and a.shape == (2, 3, 4, 8) and np.allclose(a, b, rtol=1e-5, atol=1e-6)


def _set_start(cfg, episode: int, subtask: int, delta: int) -> None:
    gt = cfg.path(cfg.stages.annotate.path)
    d = json.loads(gt.read_text())
    d["episodes"][str(episode)][subtask]["start"] += delta
    gt.write_text(json.dumps(d))


def _to_run(plan) -> dict[str, list[str]]:
    return {s: [u.unit for u in plan.units[s] if u.status == "run"] for s in plan.selected}


def test_a_boundary_edit_re_pools_one_episode_and_runs_no_teacher(demo_copy):
    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg), progress=False).ok
    _set_start(cfg, 1, 1, 2)
    plan = build_plan(cfg)
    # qc records the annotation's QA, so it re-runs too
    assert _to_run(plan) == {"ingest": [], "annotate": ["ep_000001"], "masks": [], "qc": ["ep_000001"], "geometry": [], "motion": [], "pool": ["ep_000001"],
                             "stats": ["dataset"], "release": ["dataset"]}
    report = run_plan(build_plan(cfg, until="stats"), progress=False)  # (the release is immutable: a new one needs a new version)
    assert report.ok, report.describe()
    ran = sorted((r.stage, r.unit) for r in report.results)
    assert ran == [("annotate", "ep_000001"), ("pool", "ep_000001"), ("qc", "ep_000001"), ("stats", "dataset")]


def test_adding_an_audit_row_runs_nothing(demo_copy):
    cfg_path = demo_copy()
    cfg = load_run_config(cfg_path)
    assert run_plan(build_plan(cfg, until="pool"), progress=False).ok
    import yaml

    raw = yaml.safe_load(cfg_path.read_text())
    raw["stages"].setdefault("geometry", {})["audit"] = {"rows": [[1, 3]]}
    raw["stages"].setdefault("motion", {})["audit"] = {"rows": [[1, 3]]}
    cfg_path.write_text(yaml.safe_dump(raw))
    plan = build_plan(load_run_config(cfg_path), until="pool")
    assert all(not v for v in _to_run(plan).values())


def test_a_task_manifest_edit_re_annotates_that_task_only(demo_copy):
    import yaml

    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="pool"), progress=False).ok
    man_path = cfg.path(cfg.tasks)
    man = yaml.safe_load(man_path.read_text())
    man["tasks"][1]["subtasks"][0]["entities"] = list(man["tasks"][1]["subtasks"][0]["entities"])  # same content: nothing changes
    man_path.write_text(yaml.safe_dump(man))
    assert all(not v for v in _to_run(build_plan(cfg, until="pool")).values())
    gt = json.loads(cfg.path(cfg.stages.annotate.path).read_text())
    task0 = man["tasks"][0]["task"]
    ep_of_task0 = [int(k) for k, rows in gt["episodes"].items() if rows[0]["description"] == man["tasks"][0]["subtasks"][0]["description"]]
    desc = man["tasks"][0]["subtasks"][0]["description"]
    man["tasks"][0]["subtasks"][0]["description"] = desc  # unchanged text; the annotation file must keep matching
    man["tasks"][0]["phrases"] = {man["tasks"][0]["entities"][0]: "a thing"}
    man_path.write_text(yaml.safe_dump(man))
    plan = build_plan(cfg, until="pool")
    assert _to_run(plan)["annotate"] == [f"ep_{e:06d}" for e in ep_of_task0] and _to_run(plan)["geometry"] == [], (task0, _to_run(plan))


def test_one_teacher_build_per_worker_process(demo_copy):
    from focal_prep.engine import models

    cfg = load_run_config(demo_copy())
    models.clear_models()
    models.BUILDS.clear()
    plan = build_plan(cfg, until="motion")
    assert not [k for k in models.BUILDS if "teacher" in k], "planning must not build a teacher"
    report = run_plan(plan, SerialExecutor(), progress=False)
    assert report.ok
    geo = [r for r in report.results if r.stage == "geometry"]
    assert len(geo) == 2
    # geometry teacher, motion teacher, manual annotator: built once each, used by 2 episodes each
    assert sorted(models.BUILDS.values()) == [1, 1, 1]


def test_worker_processes_build_their_teacher_once(demo_copy, tmp_path):
    import yaml

    cfg_path = demo_copy()
    raw = yaml.safe_load(cfg_path.read_text())
    raw["output_root"] = str(tmp_path / "par")
    cfg_path.write_text(yaml.safe_dump(raw))
    cfg = load_run_config(cfg_path)
    assert run_plan(build_plan(cfg, until="masks"), progress=False).ok
    # the geometry of 2 episodes on 1 worker process: 2 units, 1 teacher build
    report = run_plan(build_plan(cfg, stage="geometry", force=True), LocalProcessExecutor(1), progress=False)
    assert report.ok
    geo = [r for r in report.results if r.stage == "geometry"]
    pids = {r.worker["pid"] for r in geo}
    assert len(pids) == 1
    builds = [sum(v for k, v in r.worker["model_builds"].items() if k.startswith("geometry_teacher")) for r in geo]
    assert builds == [1, 1], builds  # the second unit reused the first unit's teacher


def test_gpu_stages_pin_one_gpu_per_worker(demo_copy, monkeypatch):
    from focal_prep.engine.stage import Resources

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,5")
    cfg = load_run_config(demo_copy())
    plan = build_plan(cfg, until="ingest")
    # a cheap stage declared as a GPU stage: the pinning is the executor's, whatever the stage
    plan.specs = [s.model_copy(update={"resources": Resources(gpus=1)}) if s.name == "ingest" else s for s in plan.specs]
    report = run_plan(plan, LocalProcessExecutor(2), progress=False)
    assert report.ok, report.describe()
    by_pid = {r.worker["pid"]: r.worker["cuda_visible_devices"] for r in report.results}
    assert set(by_pid.values()) <= {"3", "5"} and len(set(by_pid.values())) == len(by_pid)
    cpu = run_plan(build_plan(cfg, stage="ingest", force=True), LocalProcessExecutor(2), progress=False)
    assert {r.worker["cuda_visible_devices"] for r in cpu.results} == {"3,5"}  # CPU stages get no pinning


def _cache_dir(cfg, stage, ep):
    return next((cfg.path(cfg.output_root) / "cache" / stage / f"ep_{ep:06d}").glob("*/record.json")).parent


def test_an_annotation_naming_an_entity_without_masks_is_a_named_error(demo_copy):
    import yaml

    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="pool"), progress=False).ok
    # the annotation names an entity that the task manifest (and so the masks) lacks
    man_path = cfg.path(cfg.tasks)
    man = yaml.safe_load(man_path.read_text())
    gt_path = cfg.path(cfg.stages.annotate.path)
    gt = json.loads(gt_path.read_text())
    gt["episodes"]["0"][0]["entities"] = ["bowl", "spoon"]
    gt_path.write_text(json.dumps(gt))
    man["tasks"][0]["entities"].append("spoon")
    man_path.write_text(yaml.safe_dump(man))
    # masks re-run for task 0's episodes (a new entity): the sim source has no such entity
    report = run_plan(build_plan(cfg, until="pool"), progress=False)
    assert [f.stage for f in report.failures] == ["masks"] and "'spoon'" in report.failures[0].message
    # and pool itself refuses an annotation naming an entity outside the masks' table
    from focal_prep.stages.pool import scope_bits
    from focal_prep.stages.annotation_files import read_annotation
    from focal_prep.errors import DataError

    ann = read_annotation(_cache_dir(cfg, "annotate", 0))
    ann.subtasks[0].entities = ["bowl", "spoon"]
    with pytest.raises(DataError, match=r"episode 0, frame 0: subtask 0 names entity 'spoon', which has no mask"):
        scope_bits(ann, ["bowl", "drawer", "plate"], ann.length, 0)


def test_damaged_atom_caches_are_named_errors(demo_copy):
    from focal_prep.stages.common import ATOMS_FILE, AtomSums

    cfg = load_run_config(demo_copy())
    assert run_plan(build_plan(cfg, until="pool"), progress=False).ok
    d = _cache_dir(cfg, "geometry", 0)
    atoms = AtomSums.load(d / ATOMS_FILE)
    good = (d / ATOMS_FILE).read_bytes()

    atoms.sums[5, 3] = np.nan
    atoms.save(d / ATOMS_FILE)
    report = run_plan(build_plan(cfg, stage="pool", episodes=[0], force=True), progress=False)
    assert len(report.failures) == 1 and "NaN or Inf" in report.failures[0].message and f"frame {int(atoms.frame[5])}" in report.failures[0].message

    (d / ATOMS_FILE).write_bytes(good)
    atoms = AtomSums.load(d / ATOMS_FILE)
    atoms.code[0] = 1 << 10  # an atom the masks do not have
    atoms.save(d / ATOMS_FILE)
    report = run_plan(build_plan(cfg, stage="pool", episodes=[0], force=True), progress=False)
    assert len(report.failures) == 1 and "do not match the masks' atoms" in report.failures[0].message and "frame 0" in report.failures[0].message
    (d / ATOMS_FILE).write_bytes(good)

    # masks edited under a finished teacher unit: pool names the stale cache without reading a mask pixel
    from focal_prep.masks import EpisodeMasks
    from focal_prep.stages.common import MASKS_FILE

    m_dir = _cache_dir(cfg, "masks", 0)
    masks_good = (m_dir / MASKS_FILE).read_bytes()
    m = EpisodeMasks.load(m_dir / MASKS_FILE)
    key = next(iter(m.masks))
    m.masks[key][3, 0, 0] = ~m.masks[key][3, 0, 0]
    m.save(m_dir / MASKS_FILE)
    report = run_plan(build_plan(cfg, stage="pool", episodes=[0], force=True), progress=False)
    assert len(report.failures) == 1 and "computed from other masks" in report.failures[0].message and "stale cache" in report.failures[0].message
    (m_dir / MASKS_FILE).write_bytes(masks_good)
    assert run_plan(build_plan(cfg, stage="pool", episodes=[0], force=True), progress=False).ok


def test_pool_reads_the_atom_cache_not_the_mask_planes(tmp_path, monkeypatch):
    """pool's cost is the atom table's: it never unpacks a mask plane (the teacher pass sealed its
    cache with the masks file's SHA-256 and per-(frame, view) checksums of the codes)."""
    from focal_prep.masks import EpisodeMasks
    from focal_prep.stages.common import AtomSums

    dirs = synthetic_units(tmp_path / "ep", 12, 48, 64)
    atoms = AtomSums.load(dirs["geometry"] / "atoms.npz")
    assert atoms.partition.shape == (12, 2) and len(atoms.masks_sha256) == 64
    masks = EpisodeMasks.load(dirs["masks"] / "masks.npz")
    want = {(int(f), int(v)): set() for f, v in zip(atoms.frame, atoms.view)}
    for f, v, c in zip(atoms.frame, atoms.view, atoms.code):
        want[(int(f), int(v))].add(int(c))
    for (f, v), codes in want.items():  # the cached partition is the masks' partition
        assert codes == set(np.unique(masks.frame_codes(["image", "wrist_image"][v], f)).tolist())

    def no_planes(*a, **k):
        raise AssertionError("pool unpacked mask planes")

    monkeypatch.setattr(EpisodeMasks, "load", no_planes)
    monkeypatch.setattr(EpisodeMasks, "frame_codes", no_planes)
    time_pool(dirs, 12, ["image", "wrist_image"], "image", tmp_path / "ep", 1)
    with np.load(tmp_path / "ep" / "pool-0" / "geometry.npz") as z:
        assert z["valid|subtask"].any() and np.isfinite(z["target|subtask"]).all()


def test_audit_tolerance_passes_a_bf16_teacher_and_fails_a_drift():
    torch = pytest.importorskip("torch")
    from focal_prep.release.audit import TEACHER_RTOL, rel_diff

    rng = np.random.default_rng(0)
    F = rng.standard_normal((1369, 2048)).astype(np.float32)
    w = rng.random((4, 1369))
    cached = w @ F.astype(np.float64)
    bf16 = torch.from_numpy(F).bfloat16().float().numpy()
    d = rel_diff(w @ bf16.astype(np.float64), cached)
    assert d <= TEACHER_RTOL["bfloat16"] and d > TEACHER_RTOL["float32"]
    assert rel_diff(w @ (F * 1.05).astype(np.float64), cached) > TEACHER_RTOL["bfloat16"]
