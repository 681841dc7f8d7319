"""VLM annotator (issue 13): real servers on loopback, the in-process backend, crafted answers.

The tiny random Qwen3-VL answers garbage: those tests check plumbing (requests made, cached,
recorded, flagged), never accuracy. The scripted server proves validation, repair, re-prompt,
retry and flagging with answers written to exercise each path.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

pytest.importorskip("openai", reason="needs the vlm extra: pip install 'focal-prep[vlm]'")

from focal_prep.annotators.vlm import TOTALS, VLMAnnotator, parse_answer  # noqa: E402
from focal_prep.annotators.vlm_backends import VLMRequestError  # noqa: E402
from focal_prep.config import VLMAnnotatorParams, load_run_config  # noqa: E402
from focal_prep.errors import ConfigError, DataError  # noqa: E402
from focal_prep.sources import source_for  # noqa: E402
from focal_prep.stages.common import task_spec_for  # noqa: E402

from .vlm_servers import ScriptedServer, TransformersServe, free_port  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "demo" / "robosuite"
GT = {int(k): v for k, v in json.loads((DEMO / "ground_truth.json").read_text())["episodes"].items()}


def write_config(tmp: Path, vlm: dict, review: bool = False, **annotate) -> Path:
    """A run config over the shipped robosuite demo, outputs under ``tmp``."""
    ann = {"annotator": "vlm", **vlm, **annotate}
    if review:
        ann["review"] = "review.json"
    cfg = {"dataset": {"root": str(DEMO / "dataset")}, "tasks": str(REPO / "manifests" / "demo" / "robosuite_tasks.yaml"),
           "views": {"geometry": ["image"], "motion": "image"}, "output_root": "out",
           "stages": {"ingest": {"decode_check": False}, "annotate": ann}}
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "run.yaml").write_text(yaml.safe_dump(cfg))
    return tmp / "run.yaml"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    cfg = load_run_config(write_config(tmp_path_factory.mktemp("vlmcfg"), {"model": "scripted", "base_url": "http://127.0.0.1:9/v1", "views": ["image"]}))
    src = source_for(cfg)
    eps = {e.episode_index: e for e in src.episodes()}
    return cfg, src, eps


def gt_answer(ep: int, shift: int = 0) -> str:
    return json.dumps({"subtasks": [{"index": i, "start": r["start"] + (shift if i else 0), "entities": r["entities"]} for i, r in enumerate(GT[ep])]})


def which_episode(body: dict) -> int:
    """The demo episode a request is about, read from its prompt ("frames 0 to N-1")."""
    text = body["messages"][0]["content"][-1]["text"]
    return next(e for e, n in {0: 130, 1: 64, 2: 119, 3: 65}.items() if f"frames 0 to {n - 1};" in text)


def scripted(url: str | list[str], tmp: Path, **over) -> VLMAnnotator:
    p = VLMAnnotatorParams(**{"model": "scripted", "base_url": url, "views": ["image"], "tile_size": 64, "max_retries": 2, "timeout_s": 5, **over})
    return VLMAnnotator(p, cache_root=tmp / "cache")


def annotate(ann: VLMAnnotator, demo, ep: int):
    cfg, src, eps = demo
    return ann.annotate(src, eps[ep], task_spec_for(cfg, eps[ep]))


# ----------------------------------------------------------------------------- parsing (pure)


@pytest.mark.parametrize("text, ok", [
    ('{"subtasks": []}', True),
    ('```json\n{"subtasks": []}\n```', True),
    ('<think>first {"no": 1}</think>{"subtasks": []}', True),
    ('reasoning left open </think> {"subtasks": []}', True),
    ('{"subtasks": [{"index": 0, "start": 0, "entit', False),
    ("I cannot see the frames", False),
    ('{"subtasks": [{"index": "zero", "start": 0, "entities": []}]}', False),
])
def test_parse_answer_strips_think_and_fences(text, ok):
    ans, why = parse_answer(text)
    assert (ans is not None) == ok, why
    assert (why is None) == ok


# ----------------------------------------------------------------------------- scripted server


def test_valid_answer_request_and_cache(demo, tmp_path):
    with ScriptedServer(lambda b, n: {"text": gt_answer(0)}) as srv:
        ann = scripted(srv.url, tmp_path, structured_output="vllm")
        rec = annotate(ann, demo, 0)
        assert rec.starts == [r["start"] for r in GT[0]] and rec.validation["ok"] and not rec.validation["flagged"]
        assert [s.entities for s in rec.subtasks] == [r["entities"] for r in GT[0]]
        body = srv.bodies[0]
        assert body["response_format"]["type"] == "json_schema" and body["structured_outputs"]["json"]["required"] == ["subtasks"]
        images = [c for c in body["messages"][0]["content"] if c["type"] == "image_url"]
        assert images and images[0]["image_url"]["url"].startswith("data:image/png;base64,")
        # a second annotator over the same cache makes no request and writes the same bytes
        again = annotate(scripted(srv.url, tmp_path, structured_output="vllm"), demo, 0)
        assert srv.count == 1 and again.to_json() == rec.to_json()


def test_fenced_json_with_think_block_and_repairs(demo, tmp_path):
    a = json.loads(gt_answer(1))
    a["subtasks"][0]["start"] = 3  # first start not 0
    a["subtasks"][0]["entities"] += ["the robot gripper"]
    a["subtasks"][1]["entities"] = ["Blue Cube", "green cube"]
    a["subtasks"].reverse()  # listed out of order
    text = "<think>the cube moves at 21</think>\n```json\n" + json.dumps(a) + "\n```"
    with ScriptedServer(lambda b, n: {"text": text}) as srv:
        rec = annotate(scripted(srv.url, tmp_path), demo, 1)
    assert srv.count == 1 and rec.validation["ok"] and rec.starts == [0, 21]
    assert [s.entities for s in rec.subtasks] == [["blue_cube"], ["blue_cube", "green_cube"]]
    joined = " | ".join(rec.repairs)
    for part in ("sorted the items", "first start 3 set to 0", "dropped 'the robot gripper'", "'Blue Cube' read as 'blue_cube'"):
        assert part in joined


def test_snap_to_gripper_event_within_tolerance(demo, tmp_path):
    cfg, src, eps = demo
    events = scripted("http://127.0.0.1:9/v1", tmp_path, gripper={})._gripper_events(src, eps[0])
    assert events[:4] == [6, 22, 57, 82]  # the demo's grasps and releases of episode 0
    a = json.loads(gt_answer(0))
    for it, s in zip(a["subtasks"], [0, 24, 59, 86]):  # 2, 2 and 4 frames after an event
        it["start"] = s
    with ScriptedServer(lambda b, n: {"text": json.dumps(a)}) as srv:
        rec = annotate(scripted(srv.url, tmp_path, gripper={}, snap_tolerance_frames=3), demo, 0)
    assert rec.starts == [0, 22, 57, 86] and sum("snapped to the gripper event" in r for r in rec.repairs) == 2


ONE_ITEM = json.dumps({"subtasks": [{"index": 0, "start": 0, "entities": ["blue_cube"]}]})
BACKWARDS = json.dumps({"subtasks": [{"index": 0, "start": 0, "entities": ["blue_cube"]}, {"index": 1, "start": 0, "entities": ["blue_cube"]}]})


@pytest.mark.parametrize("first, errtext", [
    ('{"subtasks": [{"index": 0, "start": 0, "entities": ["blue_cu', "not valid JSON"),  # truncated
    (ONE_ITEM, "is missing"),  # a missing description
    (BACKWARDS, "must strictly increase"),  # starts going backwards
], ids=["truncated", "missing-description", "backwards"])
def test_invalid_then_reprompt_succeeds(demo, tmp_path, first, errtext):
    replies = [first, gt_answer(1)]
    with ScriptedServer(lambda b, n: {"text": replies[min(n, 1)]}) as srv:
        rec = annotate(scripted(srv.url, tmp_path), demo, 1)
        assert srv.count == 2 and rec.validation["ok"] and rec.validation["attempts"] == 2 and rec.starts == [0, 21]
        follow = srv.bodies[1]["messages"]
        assert follow[1] == {"role": "assistant", "content": first} and errtext in follow[2]["content"][0]["text"]
        assert any(errtext in e for e in rec.raw_response["attempts"][0]["errors"])
        # the re-prompt is cached too: a rerun makes no request
        annotate(scripted(srv.url, tmp_path), demo, 1)
        assert srv.count == 2


def test_hallucinated_entity_twice_flags_episode(demo, tmp_path):
    bad = gt_answer(1).replace('"green_cube"', '"yellow_mug"')
    with ScriptedServer(lambda b, n: {"text": bad}) as srv:
        rec = annotate(scripted(srv.url, tmp_path), demo, 1)
    assert srv.count == 2
    v = rec.validation
    assert v["flagged"] and not v["ok"] and rec.review_state == "unreviewed" and "'yellow_mug' is not in the vocabulary" in v["reason"]
    assert v["fallback"] == "even" and rec.starts == [0, 32] and len(rec.raw_response["attempts"]) == 2


def test_open_vocabulary_phrase_without_mask_flags(demo, tmp_path):
    bad = gt_answer(1).replace('"green_cube"', '"wooden tray"')
    with ScriptedServer(lambda b, n: {"text": bad if n < 2 else gt_answer(1).replace('"blue_cube"', '"blue cube"')}) as srv:
        rec = annotate(scripted(srv.url, tmp_path, vocabulary="open"), demo, 1)
        assert rec.validation["flagged"] and "no mask for entity 'wooden tray': add it to the task manifest" in rec.validation["reason"]
        # an open phrase that is the manifest entity's phrase maps to the entity
        ok = annotate(scripted(srv.url, tmp_path / "other-cache", vocabulary="open"), demo, 1)
    assert ok.validation["ok"] and ok.subtasks[0].entities == ["blue_cube"]


def test_gripper_only_entity_is_an_error(demo, tmp_path):
    bad = gt_answer(1).replace('["blue_cube"]', '["gripper"]', 1)
    with ScriptedServer(lambda b, n: {"text": bad}) as srv:
        rec = annotate(scripted(srv.url, tmp_path), demo, 1)
    assert rec.validation["flagged"] and "names no entity besides the robot or gripper" in rec.validation["reason"]


def test_429_then_success_is_retried(demo, tmp_path):
    with ScriptedServer(lambda b, n: {"status": 429} if n == 0 else {"text": gt_answer(1)}) as srv:
        ann = scripted(srv.url, tmp_path)
        rec = annotate(ann, demo, 1)
    assert srv.count == 2 and rec.validation["ok"] and ann.counter.snapshot() == {"requests": 1, "cached": 0, "failed": 0}


def test_500_fails_and_is_never_cached(demo, tmp_path):
    with ScriptedServer(lambda b, n: {"status": 500} if n < 3 else {"text": gt_answer(1)}) as srv:
        ann = scripted(srv.url, tmp_path, max_retries=2)
        with pytest.raises(VLMRequestError, match="HTTP 500 after 2 retries"):
            annotate(ann, demo, 1)
        assert srv.count == 3 and ann.counter.failed == 1
        assert not list((tmp_path / "cache").rglob("*.json"))
        rec = annotate(scripted(srv.url, tmp_path), demo, 1)  # the next run asks again
        assert srv.count == 4 and rec.validation["ok"]


def test_timeout_is_a_named_error(demo, tmp_path):
    with ScriptedServer(lambda b, n: {"sleep": 1.5, "text": gt_answer(1)}) as srv:
        with pytest.raises(VLMRequestError, match="no answer within 0.3 s"):
            annotate(scripted(srv.url, tmp_path, timeout_s=0.3, max_retries=0), demo, 1)
    assert not list((tmp_path / "cache").rglob("*.json"))


def test_unreachable_server_wrong_model_missing_key(demo, tmp_path, monkeypatch):
    with pytest.raises(VLMRequestError, match="unreachable"):
        annotate(scripted(f"http://127.0.0.1:{free_port()}/v1", tmp_path, max_retries=0), demo, 1)
    with ScriptedServer(lambda b, n: {"text": gt_answer(1)}, models=("qwen3-vl",)) as srv:
        with pytest.raises(VLMRequestError, match="model not found.*served: qwen3-vl"):
            annotate(scripted(srv.url, tmp_path, max_retries=0), demo, 1)
    monkeypatch.delenv("FOCAL_TEST_KEY", raising=False)
    with pytest.raises(ConfigError, match="'FOCAL_TEST_KEY' is not set"):
        scripted("http://127.0.0.1:9/v1", tmp_path, api_key_env="FOCAL_TEST_KEY")


def test_config_errors_name_the_field(tmp_path, demo):
    from focal_prep.engine import build_plan

    with pytest.raises(ConfigError, match="stages.annotate: Value error, backend 'openai' needs `base_url`"):
        load_run_config(write_config(tmp_path / "a", {"model": "m", "views": ["image"]}))
    with pytest.raises(ConfigError, match="api_key_env is the NAME"):
        load_run_config(write_config(tmp_path / "b", {"model": "m", "base_url": "http://127.0.0.1:9/v1", "views": ["image"], "api_key_env": "sk-abc123!"}))
    cfg = load_run_config(write_config(tmp_path / "c", {"model": "m", "base_url": "http://127.0.0.1:9/v1", "views": ["image", "top_cam"]}))
    with pytest.raises(ConfigError, match=r"stages.annotate.views: \['top_cam'\] are not cameras"):
        build_plan(cfg, until="annotate", all_episodes=list(demo[2].values()))


def test_short_sampling_flags_without_request(demo, tmp_path):
    with ScriptedServer(lambda b, n: {"text": gt_answer(0)}) as srv:
        rec = annotate(scripted(srv.url, tmp_path, sample_fps=0.01, max_frames=2), demo, 0)
    assert srv.count == 0 and rec.validation["flagged"] and "raise sample_fps" in rec.validation["reason"]


def test_identity_and_episode_inputs(demo, tmp_path):
    cfg, src, eps = demo
    a, b = scripted("http://127.0.0.1:9/v1", tmp_path), scripted("http://127.0.0.1:9/v1", tmp_path, sampling={"temperature": 0.5})
    ident = a.identity()
    assert ident["kind"] == "vlm" and ident["prompt_version"] == "vlm_subtasks_v1" and len(ident["prompt_sha256"]) == 64
    assert "episode" not in json.dumps(ident) and ident != b.identity()
    i0, i1 = a.episode_inputs(eps[0], task_spec_for(cfg, eps[0])), a.episode_inputs(eps[1], task_spec_for(cfg, eps[1]))
    assert i0["frames"][0] == 0 and i0["frames"][-1] == eps[0].length - 1 and i0 != i1


# ----------------------------------------------------------------------------- review + QA + stage


@pytest.fixture()
def cli_main():
    """focal_prep.cli.main, with the logging handlers it installs removed afterwards."""
    import logging

    from focal_prep.cli import main

    lg = logging.getLogger("focal_prep")
    saved = (list(lg.handlers), lg.level)
    yield main
    lg.handlers[:], lg.level = saved[0], saved[1]


def test_review_flow_through_the_stage(tmp_path, capsys, cli_main):
    from focal_prep.engine import build_plan, run_plan

    main = cli_main

    bad = {1: gt_answer(1).replace('"green_cube"', '"yellow_mug"')}
    with ScriptedServer(lambda b, n: {"text": bad.get(which_episode(b)) or gt_answer(which_episode(b))}) as srv:
        path = write_config(tmp_path, {"model": "scripted", "base_url": srv.url, "views": ["image"], "tile_size": 64}, review=True, review_state="accepted")
        cfg = load_run_config(path)
        rep = run_plan(build_plan(cfg, until="annotate", episodes=[0, 1]), progress=False)
        assert rep.ok, rep.describe()
        n_first = srv.count
        assert main(["review", str(path)]) == 0
        out = capsys.readouterr().out
        assert "episode 1: FLAGGED, review unreviewed" in out and "yellow_mug" in out and "episode 0" not in out  # 0 is accepted by the config
        assert main(["review", str(path), "--episode", "1", "--edit-starts", "0,25", "--note", "checked"]) == 0
        plan = build_plan(load_run_config(path), until="annotate", episodes=[0, 1])
        assert [u.episode for u in plan.units["annotate"] if u.status == "run"] == [1]
        rep = run_plan(plan, progress=False)
        assert rep.ok and srv.count == n_first  # the VLM answer came from the response cache
        assert main(["review", str(path), "--episode", "1"]) == 0
        out = capsys.readouterr().out
        assert "review accepted (edit)" in out and "frames   25-63" in out
        with pytest.raises(DataError, match="review edit gives 3 starts"):
            from focal_prep.annotators.review import apply_review
            from focal_prep.annotators.review_cli import load_annotations

            rec = load_annotations(load_run_config(path))[1][0]
            apply_review(rec, {"decision": "edit", "starts": [0, 5, 9]}, task_spec_for(cfg, next(e for e in source_for(cfg).episodes() if e.episode_index == 1)))
        assert main(["review", str(path), "--sheets", "--episode", "1"]) == 0
        png = tmp_path / "out" / "review" / "ep_000001.png"
        first = png.read_bytes()
        assert first[:8] == b"\x89PNG\r\n\x1a\n" and main(["review", str(path), "--sheets", "--episode", "1"]) == 0 and png.read_bytes() == first
        capsys.readouterr()
        assert main(["review", str(path), "--qa", "--ground-truth", str(DEMO / "ground_truth.json"), "--json"]) == 0
        qa = json.loads(capsys.readouterr().out)
        assert qa["episodes"]["1"]["errors"] == [25 - 21] and qa["episodes"]["0"]["errors"] == [0, 0, 0]




def test_sampling_and_tiles():
    import numpy as np

    from focal_prep.annotators.contact_sheet import make_tiles, pack_sheets, sample_frame_indices

    assert sample_frame_indices(64, 10, 2, 48) == [0, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 55, 60, 63]
    assert sample_frame_indices(1000, 10, 10, 5) == [0, 250, 500, 749, 999]
    frames = np.full((20, 32, 48, 3), 200, np.uint8)
    tiles = make_tiles({"a": frames, "b": frames}, [0, 7, 19], 40)
    assert tiles[0].size == (120, 40) and tiles[0].getpixel((0, 0)) == (0, 0, 0)  # the frame-number box
    assert tiles[0].tobytes() != tiles[1].tobytes()  # different numbers burned in
    sheets = pack_sheets(tiles, per_sheet=2, columns=2)
    assert [s.size for s in sheets] == [(246, 40), (120, 40)]


def test_qa_errors_equal_offsets():
    from focal_prep.annotators.review import qa_report

    ref = {e: [r["start"] for r in v] for e, v in GT.items()}
    offs = {0: 3, 1: -2, 2: 5, 3: 0}
    ann = {e: [s + (offs[e] if i else 0) for i, s in enumerate(v)] for e, v in ref.items()}
    rep = qa_report(ann, ref, "ground truth")
    assert all(rep["episodes"][str(e)]["errors"] == [offs[e]] * (len(ref[e]) - 1) for e in ref)
    assert rep["total"]["max_abs"] == 5


# ----------------------------------------------------------------------------- real model: tiny Qwen3-VL


@pytest.fixture(scope="session")
def tiny_vlm(tmp_path_factory) -> Path:
    from .tiny_qwen3vl import build_tiny_qwen3vl

    return build_tiny_qwen3vl(tmp_path_factory.mktemp("tinyvlm") / "tiny-qwen3-vl")


@pytest.fixture(scope="session")
def served_tiny_vlm(tiny_vlm, tmp_path_factory):
    """Started early (see ``_start_server_early``) so its ~20 s load overlaps the other tests."""
    srv = TransformersServe(tiny_vlm, log=tmp_path_factory.mktemp("serve") / "serve.log").start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module", autouse=True)
def _start_server_early(served_tiny_vlm):
    yield


def test_transformers_serve_through_openai_client(served_tiny_vlm, tmp_path):
    from focal_prep.engine import build_plan, run_plan

    url, name = served_tiny_vlm.wait(), str(served_tiny_vlm.model_dir)
    print(f"\ntransformers serve answered /health {served_tiny_vlm.startup_s:.1f} s after it was started")
    path = write_config(tmp_path, {"model": name, "base_url": url, "views": ["image", "wrist_image"], "tile_size": 64,
                                   "sampling": {"max_tokens": 24}, "max_retries": 0, "timeout_s": 60})
    cfg = load_run_config(path)
    before = TOTALS.snapshot()
    rep = run_plan(build_plan(cfg, until="annotate", episodes=[1]), progress=False)
    assert rep.ok, rep.describe()
    mid = TOTALS.snapshot()
    made = mid["requests"] - before["requests"]
    assert made in (1, 2)  # garbage is re-prompted once (or, by luck, valid at once)
    rec_dir = next((tmp_path / "out" / "cache" / "annotate" / "ep_000001").iterdir())
    rec = json.loads((rec_dir / "annotation.json").read_text())
    assert len(rec["raw_response"]["attempts"]) == made and rec["annotator"]["model"] == name
    assert rec["validation"]["ok"] or rec["validation"]["flagged"]
    rep = run_plan(build_plan(cfg, until="annotate", episodes=[1], force=True), progress=False)
    after = TOTALS.snapshot()
    assert rep.ok and after["requests"] == mid["requests"] and after["cached"] - mid["cached"] == made
    assert json.loads((rec_dir / "annotation.json").read_text()) == rec


def test_inprocess_transformers_backend(tiny_vlm, demo, tmp_path):
    from focal_prep.engine.models import BUILDS
    from focal_prep.hashing import checkpoint_sha256

    p = VLMAnnotatorParams(backend="transformers", model=str(tiny_vlm), views=["image"], tile_size=64, max_frames=6, sampling={"max_tokens": 16}, device="cpu")
    before = dict(BUILDS)  # builds by earlier tests in this process are not this test's
    ann = VLMAnnotator(p, cache_root=tmp_path / "cache")
    ident = ann.identity()
    assert ident["backend"] == "transformers" and ident["checkpoint_sha256"] == checkpoint_sha256(tiny_vlm)
    r1 = annotate(ann, demo, 1)
    made = ann.counter.requests
    assert made == len(r1.raw_response["attempts"]) in (1, 2) and (r1.validation["ok"] or r1.validation["flagged"])
    assert all(isinstance(a["text"], str) for a in r1.raw_response["attempts"])
    r1b = annotate(VLMAnnotator(p, cache_root=tmp_path / "cache"), demo, 1)  # a new annotator: same model, cached answers
    new = {k: v - before.get(k, 0) for k, v in BUILDS.items() if v != before.get(k, 0)}
    assert r1b.to_json() == r1.to_json() and new and all(v == 1 for v in new.values()), new  # each component built once
