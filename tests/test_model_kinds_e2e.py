"""The model-backed kinds through `focal-prep run`, the way a user runs them (issue 23, item 2).

On the synthetic demo (tests/conftest.py's: 64 px, one episode per task; its expert moves 3x
faster, 29 and 19 frames, because every model runs on every frame), with tiny random-weight
models saved as local `from_pretrained` folders: the transformers VLM annotator (in-process
backend, the tiny Qwen3-VL of tests/tiny_qwen3vl.py), and the mask sources grounded-sam2 and
sam3 (tests/tiny_segment_models.py). One run per mask source, both with the VLM annotator,
sharing one output root; each command has a timeout (a hang fails the test, with every
thread's stack), and each release must pass `focal-prep verify --config` and `focal-prep audit`.

Random weights answer garbage: the VLM's answers are flagged (fallback boundaries) unless valid
by luck; a review file accepts them, so that subtask targets are pooled over the models' masks
and the audit checks them. `on_bad_episode: exclude` lets a garbage result be refused where the
pipeline refuses it, but at least one episode must reach the release. What is asserted is what
garbage cannot fake: records, provenance (the model folders' hashes), shapes.
"""

from __future__ import annotations

import faulthandler
import json
import logging
import sys
import threading
from pathlib import Path

import pytest

pytest.importorskip("transformers", reason="needs the vlm and segment extras")

from .conftest import SIZE, copy_demo  # noqa: E402

RUN_TIMEOUT_S = 900  # generous for a loaded 2-core machine; a hang still fails


def cli(argv: list[str], timeout_s: float = RUN_TIMEOUT_S) -> tuple[int, str]:
    """``focal-prep ARGV`` (focal_prep.cli.main) in a thread with a time limit: (exit code,
    stdout). A command still running at the limit fails the test with every thread's stack."""
    import contextlib
    import io

    from focal_prep.cli import main

    lg = logging.getLogger("focal_prep")
    saved = (list(lg.handlers), lg.level, lg.propagate)
    out, result = io.StringIO(), {}

    def target():
        try:
            with contextlib.redirect_stdout(out):
                result["rc"] = main(argv)
        except BaseException as e:  # reported below
            result["error"] = e

    t = threading.Thread(target=target, name="focal-prep-cli", daemon=True)
    t.start()
    t.join(timeout_s)
    lg.handlers[:], lg.level, lg.propagate = saved
    if t.is_alive():
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        pytest.fail(f"focal-prep {' '.join(argv)} did not finish within {timeout_s} s (hang? stacks above)")
    if "error" in result:
        raise result["error"]
    return result["rc"], out.getvalue()


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory) -> dict[str, Path]:
    from .tiny_qwen3vl import build_tiny_qwen3vl
    from .tiny_segment_models import save_tiny_grounding_dino, save_tiny_sam2_video, save_tiny_sam3_video

    d = tmp_path_factory.mktemp("e2e_models")
    return {"vlm": build_tiny_qwen3vl(d / "tiny-qwen3-vl"), "gdino": save_tiny_grounding_dino(d / "gdino"),
            "sam2": save_tiny_sam2_video(d / "sam2"), "sam3": save_tiny_sam3_video(d / "sam3", size=56, max_num_objects=3)}


def _vlm(models) -> dict:
    return {"annotator": "vlm", "backend": "transformers", "model": str(models["vlm"]), "views": ["image"], "tile_size": 32,
            "max_frames": 6, "sampling": {"max_tokens": 12}, "device": "cpu", "review": "review.json"}


MASKS = {
    # thresholds at 0 so that random weights still detect (and prompt SAM 2 / keep SAM 3 objects)
    "grounded-sam2": lambda m: {"source": "grounded-sam2", "detector": str(m["gdino"]), "segmenter": str(m["sam2"]), "box_threshold": 0.0,
                                "text_threshold": 0.0, "min_label_similarity": 0.1, "keyframe_interval": 8, "device": "cpu"},
    "sam3": lambda m: {"source": "sam3", "model": str(m["sam3"]), "score_threshold": 0.0, "window_frames": 32, "device": "cpu"},
}


@pytest.fixture(scope="session")
def fast_demo_src(tmp_path_factory) -> Path:
    from focal_prep.demo import synthetic

    return synthetic.make_synthetic_demo(tmp_path_factory.mktemp("fast_demo") / "demo", episodes_per_task=1, size=SIZE, seed=3, speed_factor=3.0)


@pytest.fixture(scope="session")
def releases(fast_demo_src, tiny_models, tmp_path_factory) -> dict[str, tuple[Path, Path, str]]:
    """mask source -> (run config, release folder, run output) of a whole `focal-prep run`.
    Both configs share one output root (as a user comparing mask sources would): the second
    run takes ingest and the VLM's annotations from the cache and recomputes from masks on."""
    import yaml

    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # on a loaded 2-core machine, intra-op threads spin: ~10x the CPU for tiny models
    try:
        out = {}
        first = None
        for name, masks in MASKS.items():
            over = {"on_bad_episode": "exclude", "views.geometry": ["image"], "stages.annotate": _vlm(tiny_models), "stages.masks": masks(tiny_models),
                    "stages.geometry.audit.rows": [[0, 5]], "stages.motion.audit.rows": [[0, 5]], "stages.release.name": f"e2e-{name}"}
            if first is None:
                first = cfg = copy_demo(fast_demo_src, tmp_path_factory.mktemp("e2e") / "demo", **over)
                # a reviewer accepts every episode's boundaries, so that the subtask and task
                # targets (pooled over the model masks) exist and the audit checks them
                (cfg.parent / "review.json").write_text(json.dumps({"format": "focal-prep/review@1", "episodes": {
                    str(e): {"decision": "accept"} for e in range(len(yaml.safe_load((cfg.parent / "ground_truth.json").read_text())["episodes"]))}}))
            else:
                raw = yaml.safe_load(first.read_text())
                raw["stages"]["masks"], raw["stages"]["release"]["name"] = over["stages.masks"], over["stages.release.name"]
                cfg = first.with_name(f"run-{name}.yaml")
                cfg.write_text(yaml.safe_dump(raw))
            rc, text = cli(["run", str(cfg), "--quiet"])
            assert rc == 0, text
            out[name] = (cfg, cfg.parent / "out" / "releases" / f"e2e-{name}" / "1", text)
        return out
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("source", list(MASKS))
def test_release_of_model_kinds_verifies_and_audits(releases, tiny_models, source):
    from focal_prep.hashing import checkpoint_sha256
    from focal_prep.release import ReleaseReader

    cfg, rel, text = releases[source]
    assert (rel / "manifest.json").is_file(), text
    rc, out = cli(["verify", str(rel), "--config", str(cfg)])
    assert rc == 0, out
    rc, out = cli(["audit", str(rel), str(cfg)])
    assert rc == 0, out

    man = json.loads((rel / "manifest.json").read_text())
    r = ReleaseReader(rel)
    eps = [row["episode_index"] for row in r.episodes.to_pylist() if not row["excluded"]]
    assert len(eps) >= 1 and len(r) > 0, man["excluded_episodes"]  # garbage may be refused, but not everything
    prov = json.dumps(man)
    # provenance: each model folder's hash, as the backends compute it
    assert checkpoint_sha256(tiny_models["vlm"]) in prov
    for key in (("gdino", "sam2") if source == "grounded-sam2" else ("sam3",)):
        assert checkpoint_sha256(tiny_models[key]) in prov, key
    for e in eps:
        a = r.episode(e)
        assert a["annotator"]["backend"] == "transformers" and a["annotator"]["checkpoint_sha256"] == checkpoint_sha256(tiny_models["vlm"])
        attempts = a["raw_response"]["attempts"]
        assert 1 <= len(attempts) <= 2 and all(isinstance(x["text"], str) for x in attempts)  # the model's own answers
        assert a["validation"]["ok"] or a["validation"]["flagged"]  # garbage is flagged, unless valid by luck
        assert a["review_state"] == "accepted"  # the review file's decision
        assert a["subtask_starts"][0] == 0 and a["subtask_starts"] == sorted(set(a["subtask_starts"]))
    # the reviewed boundaries make subtask targets, pooled over the model's masks
    assert any(r.column("geometry_valid_subtask")) or any(r.column("motion_valid_subtask")), "no subtask target: the masks are all empty?"


@pytest.mark.parametrize("source", list(MASKS))
def test_model_masks_have_the_episode_shapes(releases, source):
    """The masks behind each released episode (its masks unit, by the fingerprint the release
    records): one boolean [T, H, W] mask per (view, entity) of its task, with QA."""
    from focal_prep.config import load_run_config
    from focal_prep.engine.store import FP_DIR_CHARS
    from focal_prep.masks import EpisodeMasks
    from focal_prep.release import ReleaseReader
    from focal_prep.sources import source_for
    from focal_prep.stages.common import episode_entities

    cfg_path, rel, _ = releases[source]
    cfg = load_run_config(cfg_path)
    eps = {e.episode_index: e for e in source_for(cfg).episodes()}
    rows = [r for r in ReleaseReader(rel).episodes.to_pylist() if not r["excluded"]]
    assert rows
    for row in rows:
        ep = eps[row["episode_index"]]
        unit = cfg.path(cfg.output_root) / "cache" / "masks" / f"ep_{ep.episode_index:06d}" / row["fingerprint_masks"][:FP_DIR_CHARS]
        m = EpisodeMasks.load(unit / "masks.npz")
        assert sorted(e for _, e in m.masks) == sorted(episode_entities(cfg, ep)) and {v for v, _ in m.masks} == {"image"}
        for arr in m.masks.values():
            assert arr.shape == (ep.length, ep.cameras["image"].height, ep.cameras["image"].width) and arr.dtype == bool
        qa = json.loads((unit / "qa.json").read_text())
        assert set(qa["image"]) == set(episode_entities(cfg, ep)) and all("source" in q for q in qa["image"].values())  # the model's own QA
