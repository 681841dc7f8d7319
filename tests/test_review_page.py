"""The review page (`focal-prep review CONFIG --serve`) in a real browser.

Headless Chromium from the system (Debian's `chromium`; scripts/test.sh installs it) driven by
Playwright, against `focal-prep review --serve` started as a user starts it (a child process;
tests/browser.py). Without Chromium or Playwright these tests FAIL, naming what is missing;
only FOCAL_PREP_NO_BROWSER=1 makes them skip (CI never sets it).

- the synthetic demo's full pipeline (conftest's demo_release, copied): list, keyboard,
  drag a boundary, change an entity, accept; the review file's content; `focal-prep run
  --dry-run` plans annotate + pool of that episode only; the page's run button applies it;
  a stale edit from a second page is refused; the token and path-escape guards;
- the shipped robosuite demo (masks and annotations only): time to first frame and per scrub
  step (printed), overlays and relevance drawn, snapping to gripper events.
"""

from __future__ import annotations

import contextlib
import http.client
import io
import json
import os
import shutil
import threading
from pathlib import Path

import pytest
import yaml

from focal_prep.annotators.review import FORMAT, StaleDecision, entry_version, read_review, write_review_entry

from .browser import NO_BROWSER_ENV, InProcessServer, ReviewServer, launch_chromium, measure_episode

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "review-page-test-token-0123"


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def browser():
    try:
        pw, b = launch_chromium()
    except Exception as e:  # noqa: BLE001 - named below
        if os.environ.get(NO_BROWSER_ENV) == "1":
            pytest.skip(f"{NO_BROWSER_ENV}=1: no browser here ({e})")
        pytest.fail(f"the review page's browser tests need Chromium and Playwright: {e}\n"
                    f"(scripts/test.sh installs both; {NO_BROWSER_ENV}=1 skips these tests knowingly)", pytrace=False)
    yield b
    b.close()
    pw.stop()


@pytest.fixture(scope="session")
def synthetic_run(demo_release, tmp_path_factory) -> Path:
    """A private copy of the synthetic demo's finished run (cache and release), with a review file."""
    cfg_path, _ = demo_release
    dst = tmp_path_factory.mktemp("review") / "demo"
    shutil.copytree(cfg_path.parent, dst)
    raw = yaml.safe_load((dst / "run.yaml").read_text())
    raw["stages"]["annotate"]["review"] = "review.json"
    (dst / "run.yaml").write_text(yaml.safe_dump(raw))
    return dst / "run.yaml"


@pytest.fixture(scope="session")
def synthetic_server(synthetic_run):
    """Bound to every address (0.0.0.0), so with a token; the tests reach it on loopback."""
    srv = ReviewServer(synthetic_run, "--host", "0.0.0.0", "--token", TOKEN, "--ground-truth", str(synthetic_run.parent / "ground_truth.json"))
    yield srv
    srv.stop()


GT_ROBOSUITE = {int(k): v for k, v in json.loads((ROOT / "demo/robosuite/ground_truth.json").read_text())["episodes"].items()}
LENGTHS = {0: 130, 1: 64, 2: 119, 3: 65}


def scripted_answer(body: dict, n: int) -> dict:
    """A VLM answer for the robosuite demo: the ground truth one frame late (snapped back to the
    gripper events), except episode 1, which names an entity the task lacks (flagged)."""
    text = body["messages"][0]["content"][-1]["text"]
    ep = next(e for e, n in LENGTHS.items() if f"frames 0 to {n - 1};" in text)
    ents = lambda r: ["yellow_mug"] if ep == 1 and r["start"] else r["entities"]  # noqa: E731
    return {"text": json.dumps({"subtasks": [{"index": i, "start": r["start"] + (1 if i else 0), "entities": ents(r)} for i, r in enumerate(GT_ROBOSUITE[ep])]})}


@pytest.fixture(scope="session")
def robosuite_run(tmp_path_factory) -> Path:
    """The shipped robosuite demo with a private output root, annotated by the VLM annotator
    against a scripted loopback server (the page then shows its answers, repairs and a flagged
    episode), run up to masks."""
    pytest.importorskip("openai", reason="needs the vlm extra: pip install 'focal-prep[vlm]'")
    from focal_prep.config import load_run_config
    from focal_prep.engine import build_plan, run_plan

    from .vlm_servers import ScriptedServer

    tmp = tmp_path_factory.mktemp("review_robosuite")
    raw = yaml.safe_load((ROOT / "manifests/demo/robosuite.yaml").read_text())
    raw["dataset"]["root"] = str(ROOT / "demo/robosuite/dataset")
    raw["tasks"] = str(ROOT / "manifests/demo/robosuite_tasks.yaml")
    raw["output_root"] = str(tmp / "out")
    raw["stages"]["masks"]["sidecar"] = str(ROOT / "demo/robosuite/sidecar")
    with ScriptedServer(scripted_answer) as vlm:
        raw["stages"]["annotate"] = {"annotator": "vlm", "model": "scripted", "base_url": vlm.url, "views": ["image"], "tile_size": 64,
                                     "gripper": {}, "snap_tolerance_frames": 3, "max_retries": 0, "review": str(tmp / "review.json")}
        (tmp / "run.yaml").write_text(yaml.safe_dump(raw))
        rep = run_plan(build_plan(load_run_config(tmp / "run.yaml"), until="masks"), progress=False)
    assert rep.ok, rep.describe()
    return tmp / "run.yaml"


@pytest.fixture(scope="session")
def robosuite_server(robosuite_run):
    """In this process (the command line's own path is the synthetic server's)."""
    srv = InProcessServer(robosuite_run, ground_truth=ROOT / "demo/robosuite/ground_truth.json")
    yield srv
    srv.stop()


def cli(*args: str) -> tuple[int, str]:
    """focal_prep.cli.main in this process (its logging handlers put back afterwards)."""
    import logging

    from focal_prep.cli import main

    lg = logging.getLogger("focal_prep")
    saved = (list(lg.handlers), lg.level)
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            code = main(list(args))
    finally:
        lg.handlers[:], lg.level = saved
    return code, out.getvalue()


def planned_runs(cfg: Path, *extra: str) -> set[str]:
    """`focal-prep run CONFIG --dry-run`: the units it would run, as 'stage unit'."""
    code, out = cli("run", str(cfg), "--dry-run", *extra)
    assert code == 0, out
    return {f"{stage} {line.split()[0]}" for stage, line in _plan_lines(out) if " run:" in line}


def _plan_lines(out: str):
    stage = None
    for line in out.splitlines():
        if line.startswith("  ") and not line.startswith("    "):
            stage = line.strip().split(":")[0]
        elif line.startswith("    "):
            yield stage, line.strip()


def request(port: int, method: str, path: str, headers: dict | None = None, body: bytes | None = None) -> tuple[int, dict, bytes]:
    """A raw HTTP request (the path is sent exactly as given: no client-side normalisation)."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        headers = {"Host": f"127.0.0.1:{port}", **(headers or {})}
        c.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for k, v in headers.items():
            c.putheader(k, v)
        if body is not None:
            c.putheader("Content-Length", str(len(body)))
        c.endheaders(body)
        r = c.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        c.close()


def new_page(browser, server: ReviewServer, token: str | None = None):
    ctx = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url + (f"?token={token}" if token else ""))
    page.wait_for_selector("#episodes tbody tr[data-episode]")
    return page, errors


def drag_boundary(page, boundary: int, to_frame: int, length: int, shift: bool = False) -> int:
    """Drag a boundary handle with the mouse to where `to_frame` is on the timeline; the new start."""
    handle = page.locator(f'.handle[data-boundary="{boundary}"]')
    box = handle.bounding_box()
    track = page.locator("#track-annotation").bounding_box()
    x0, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    x1 = track["x"] + (to_frame + 0.25) / length * track["width"]  # a boundary sits at the left edge of its frame
    if shift:
        page.keyboard.down("Shift")
    page.mouse.move(x0, y)
    page.mouse.down()
    for k in range(1, 9):
        page.mouse.move(x0 + (x1 - x0) * k / 8, y)
    page.mouse.up()
    if shift:
        page.keyboard.up("Shift")
    return int(page.locator(f'.handle[data-boundary="{boundary}"]').get_attribute("aria-valuenow"))


# ----------------------------------------------------------------------------- the review flow
def test_review_flow_in_the_browser(browser, synthetic_run, synthetic_server):
    srv = synthetic_server
    assert planned_runs(synthetic_run) == set(), "the copied run must be fully cached before any decision"
    review_file = synthetic_run.parent / "review.json"
    page, errors = new_page(browser, srv, TOKEN)
    rows = page.locator("#episodes tbody tr[data-episode]")
    assert rows.count() == 2 and page.locator('#counts [data-status="unreviewed"] b').inner_text() == "2"
    assert "boundary error vs ground truth" in page.locator("#qa-total").inner_text()

    page.keyboard.press("ArrowDown")  # keyboard navigation: second row, Enter opens it
    page.keyboard.press("Enter")
    page.wait_for_selector('body[data-ready="1"]', timeout=120_000)
    assert page.evaluate("location.hash") == "#/episode/1"
    detail = page.evaluate("Page.d")
    T, starts0, ents0 = detail["length"], detail["shown"]["starts"], detail["shown"]["entities"]
    gt = json.loads((synthetic_run.parent / "ground_truth.json").read_text())["episodes"]["1"]
    assert starts0 == [r["start"] for r in gt] and ents0 == [["cube"], ["cube", "box"]]

    new_start = drag_boundary(page, 1, starts0[1] + 6, T, shift=True)  # Shift: no snapping, the frame under the mouse
    assert abs(new_start - (starts0[1] + 6)) <= 1 and page.locator("#dirty").inner_text().startswith("unsaved edit")
    assert page.locator('#subtasks tr[data-subtask="1"] td.frames').inner_text() == f"{new_start}–{T - 1}"
    page.click('.chip[data-subtask="0"][data-entity="box"]')  # subtask 0 gains the box
    assert "on" in page.locator('.chip[data-subtask="0"][data-entity="box"]').get_attribute("class")
    page.keyboard.press("a")  # accept, with the edits
    page.wait_for_selector("#message.ok")

    assert json.loads(review_file.read_text()) == {"format": FORMAT, "episodes": {
        "1": {"decision": "edit", "starts": [0, new_start], "entities": [["cube", "box"], ["cube", "box"]]}}}
    assert page.locator("#status").inner_text() == "edited"
    page.wait_for_selector("#plan-units li", timeout=120_000)  # the page asks for the dry-run plan after the decision
    shown = {li.get_attribute("data-stage") + " " + li.get_attribute("data-unit") for li in page.locator("#plan-units li").all()}
    assert shown == {"annotate ep_000001", "qc ep_000001", "pool ep_000001"}  # qc records the annotation's QA
    # the command line agrees: annotate and pool of episode 1, the dataset-level stages, nothing else
    assert planned_runs(synthetic_run) == {"annotate ep_000001", "qc ep_000001", "pool ep_000001", "stats dataset", "release dataset"}

    page.click("#run-episode")  # the page runs what it showed
    page.wait_for_selector("#job[data-state]", timeout=300_000)
    assert page.locator("#job").get_attribute("data-state") == "done", page.locator("#job").inner_text()
    assert planned_runs(synthetic_run, "--episodes", "1") == set()
    assert planned_runs(synthetic_run) == {"stats dataset", "release dataset"}
    from focal_prep.annotators.review_cli import load_annotations
    from focal_prep.config import load_run_config

    rec, stale = load_annotations(load_run_config(synthetic_run))[1]
    assert not stale and rec.starts == [0, new_start] and rec.subtasks[0].entities == ["cube", "box"] and rec.review_state == "accepted"
    code, out = cli("review", str(synthetic_run), "--episode", "1")  # the command line reads the page's decision
    assert code == 0 and "review accepted (edit)" in out and f"frames {new_start:4d}-" in out
    assert page.locator("#status").inner_text() == "edited" and page.locator(".note-box").count() == 0
    page.click("#back")
    page.wait_for_selector('#episodes tbody tr[data-episode="1"] .status-edited')
    assert not errors, errors
    page.context.close()


def test_stale_edit_from_a_second_page_is_refused(browser, synthetic_run, synthetic_server):
    review_file = synthetic_run.parent / "review.json"
    a, errors_a = new_page(browser, synthetic_server, TOKEN)
    b = a.context.new_page()  # a second tab, same reviewer
    for p in (a, b):
        p.goto(synthetic_server.url + "#/episode/0")
        p.wait_for_selector('body[data-ready="0"]', timeout=120_000)
    try:
        a.click("#reject")
        a.wait_for_selector("#message.ok")
        assert read_review(review_file)["episodes"]["0"] == {"decision": "reject"}
        b.click('.chip[data-subtask="2"][data-entity="plate"]')  # B's edit, made on the version before A's
        b.click("#accept")
        b.wait_for_selector("#message.error")
        msg = b.locator("#message").inner_text()
        assert "episode 0 was changed by someone else" in msg and "now reject" in msg and "nothing was written" in msg
        assert not b.locator("#banner").is_hidden()
        assert read_review(review_file)["episodes"]["0"] == {"decision": "reject"}  # A's decision survives
        b.click("#banner button")  # reload: B now sees A's decision and may decide again
        b.wait_for_selector('body[data-ready="0"]', timeout=120_000)
        assert b.locator("#status").inner_text() == "rejected"
        assert cli("review", str(synthetic_run), "--episode", "0", "--accept")[0] == 0  # the command line changes it meanwhile
        b.click("#clear")
        b.wait_for_selector("#message.error")
        assert "now accept" in b.locator("#message").inner_text() and read_review(review_file)["episodes"]["0"] == {"decision": "accept"}
        b.click("#banner button")
        b.wait_for_selector('body[data-ready="0"]', timeout=120_000)
        b.click("#clear")
        b.wait_for_selector("#message.ok")
        assert "0" not in read_review(review_file)["episodes"]
        assert planned_runs(synthetic_run, "--episodes", "0") == set()  # no entry again: back to the cached units
        assert not errors_a
    finally:
        write_review_entry(review_file, 0, None)
        a.context.close()


def test_token_and_path_escape_are_refused(synthetic_run, synthetic_server):
    port = synthetic_server.port
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert request(port, "GET", "/api/summary")[0] == 401
    assert request(port, "GET", "/api/summary", {"Authorization": "Bearer wrong-token-123456"})[0] == 401
    assert request(port, "GET", "/static/app.js")[0] == 401  # the page's own files too
    assert request(port, "GET", "/?token=wrong-token-123456")[0] == 401
    code, headers, _ = request(port, "GET", f"/?token={TOKEN}")
    assert code == 303 and TOKEN in headers["set-cookie"] and "HttpOnly" in headers["set-cookie"]
    cookie = {"Cookie": headers["set-cookie"].split(";")[0]}
    assert request(port, "GET", "/api/summary", cookie)[0] == 200
    code, _, body = request(port, "GET", "/api/summary", auth)
    assert code == 200 and len(json.loads(body)["episodes"]) == 2

    before = read_review(synthetic_run.parent / "review.json")
    decision = json.dumps({"decision": "accept", "base_version": "none"}).encode()
    assert request(port, "POST", "/api/episodes/0/decision", auth | {"Content-Type": "text/plain"}, decision)[0] == 415  # no form posts
    assert request(port, "POST", "/api/episodes/0/decision", auth | {"Content-Type": "application/json", "Origin": "http://evil.example"}, decision)[0] == 403
    assert request(port, "POST", "/api/episodes/0/decision", {"Content-Type": "application/json"}, decision)[0] == 401
    assert read_review(synthetic_run.parent / "review.json") == before

    assert request(port, "GET", "/static/app.js", auth)[0] == 200  # the static folder does serve its files
    secrets = [b"root:x:", b"[project]", b"\"format\": \"focal-prep/annotation", b"What the review page shows"]
    for path in ["/static/../../../../../../etc/passwd", "/static/%2e%2e/%2e%2e/%2e%2e/pyproject.toml", "/static/..%2f..%2f..%2fpyproject.toml",
                 "/static/..%2fsession.py", "/static/%2e%2e%2fsession.py", "/static//etc/passwd",
                 "/api/episodes/0/frames/..%2f..%2f..%2f..%2fetc%2fpasswd/0.jpg", "/api/episodes/0/strip/..%2f..%2frun.yaml",
                 "/api/episodes/0/masks/%2e%2e", "/api/episodes/0/strip/%2fetc%2fpasswd/data", "/api/episodes/0/frames/image/-1.jpg",
                 "/api/episodes/..%2f0"]:
        code, _, body = request(port, "GET", path, auth)
        assert 400 <= code < 500, (path, code)
        assert not any(s in body for s in secrets), path
    code, _, body = request(port, "GET", "/api/episodes/0/strip/nonexistent_view", auth)
    assert code == 404 and b"not one of the run's views" in body
    code, _, body = request(port, "POST", "/api/episodes/0/decision", auth | {"Content-Type": "application/json"},
                            json.dumps({"decision": "edit", "starts": [0, 5, 999], "base_version": "none"}).encode())
    assert code == 400 and b"999" in body and b"episode 0" in body  # checked like `focal-prep review --edit-starts`
    post = lambda path, raw: request(port, "POST", path, auth | {"Content-Type": "application/json"}, raw)  # noqa: E731
    for raw, says in ((b"{not json", b"not JSON"), (b'{"decision": "accept"}', b"base_version"), (b'{"decision": "maybe", "base_version": "none"}', b"decision must be"),
                      (b'{"decision": "edit", "starts": [0, true], "base_version": "none"}', b"list of frame indices"),
                      (b'{"decision": "edit", "starts": [0, 20], "entities": [["cube"], ["spoon"]], "base_version": "none"}', b"spoon")):
        code, _, body = post("/api/episodes/1/decision", raw)
        assert code == 400 and says in body, (raw, body)
    code, _, body = post("/api/episodes/99/decision", b'{"decision": "accept", "base_version": "none"}')
    assert code == 404 and b"episode 99 is not in the dataset" in body
    assert read_review(synthetic_run.parent / "review.json") == before


def test_serving_beyond_loopback_needs_a_token(synthetic_run, tmp_path):
    code, out = cli("review", str(synthetic_run), "--serve", "--host", "0.0.0.0")
    assert code == 2 and "not a loopback address" in out and "--token" in out
    code, out = cli("review", str(synthetic_run), "--serve", "--host", "127.0.0.1", "--token", "short")
    assert code == 2 and "at least 12 characters" in out
    code, out = cli("review", str(synthetic_run), "--serve", "--accept", "--episode", "0")
    assert code == 2 and "does not combine" in out
    raw = yaml.safe_load(synthetic_run.read_text())
    del raw["stages"]["annotate"]["review"]
    no_review = synthetic_run.parent / "run_without_review.yaml"
    no_review.write_text(yaml.safe_dump(raw))
    code, out = cli("review", str(no_review), "--serve")
    assert code == 2 and "stages.annotate.review names no review file" in out


# ----------------------------------------------------------------------------- the robosuite demo
def test_robosuite_demo_page_latency_overlays_and_snapping(browser, robosuite_run, robosuite_server):
    srv = robosuite_server
    # loopback without a token: only loopback names are answered in the Host header (any port:
    # an ssh tunnel), never another site's name (DNS rebinding)
    assert request(srv.port, "GET", "/api/summary", {"Host": f"127.0.0.1:{srv.port}"})[0] == 200
    assert request(srv.port, "GET", "/api/summary", {"Host": "localhost:9999"})[0] == 200
    assert request(srv.port, "GET", "/api/summary", {"Host": f"evil.example:{srv.port}"})[0] == 403
    page, errors = new_page(browser, srv)
    assert page.locator("#episodes tbody tr[data-episode]").count() == 4
    flagged = page.locator('#episodes tbody tr[data-episode="1"]')
    assert flagged.locator(".status-flagged").count() == 1 and "yellow_mug" in flagged.locator(".flag.bad").first.inner_text()
    page.select_option("#f-status", "flagged")  # the filter: only the flagged episode is left
    assert [r.get_attribute("data-episode") for r in page.locator("#episodes tbody tr[data-episode]").all()] == ["1"]
    page.select_option("#f-status", "")

    strips = robosuite_run.parent / "out" / "review" / "strips" / "ep_000000"
    assert not strips.exists()
    cold = measure_episode(page, srv.url, 0, steps=20)
    assert cold["drawn"] == [cold["frame_after"]] * 2  # both views show the frame the scrubber is on
    assert len(list(strips.glob("*.jpgs"))) == 2  # one strip per view, decoded once
    page.reload()
    warm = measure_episode(page, srv.url, 0, steps=20)
    print(f"\nreview page on the robosuite demo (episode 0: 130 frames, 2 views of 128x128, Chromium {browser.version}):"
          f"\n  time to first frame: {cold['first_frame_ms']:.0f} ms with the strip decoded now, {warm['first_frame_ms']:.0f} ms from the strip cache"
          f"\n  whole strips {cold['strip_ms']:.0f} / {warm['strip_ms']:.0f} ms, masks {cold['masks_ms']:.0f} / {warm['masks_ms']:.0f} ms"
          f"\n  scrub step (key press to frame and overlays painted): median {cold['scrub_median_ms']:.1f} ms, max {cold['scrub_max_ms']:.1f} ms "
          f"over 20 steps; after reload median {warm['scrub_median_ms']:.1f} ms")

    # the VLM's answer, its repairs (snapped to gripper events) and validation, ground truth beside it
    d = page.evaluate("Page.d")
    assert d["annotation"]["annotator"]["kind"] == "vlm" and d["shown"]["starts"] == [0, 22, 57, 82]
    assert page.locator("#repairs li").count() == 3 and "snapped to the gripper event at frame 22" in page.locator("#repairs").inner_text()
    assert "attempt 1" in page.locator("#annotator-panel pre").last.inner_text()
    assert page.locator("#track-gt .seg").count() == 4 and "errors (annotation − ground truth): -2, -2, -1" in page.locator("#gt-panel").inner_text()

    # overlays: masks on at the current frame, relevance dims what the current subtask does not involve
    alpha = "Page.views[0].ctx.getImageData(0, 0, Page.views[0].width, Page.views[0].height).data.filter((_, i) => i % 4 === 3)"
    page.check('input[name="scope"][value="none"]')
    tinted = page.evaluate(f"{alpha}.filter(a => a > 0).length")
    page.keyboard.press("m")  # all masks off
    assert page.evaluate(f"{alpha}.filter(a => a > 0).length") == 0 < tinted
    page.check('input[name="scope"][value="subtask"]')
    dimmed_subtask = page.evaluate(f"{alpha}.filter(a => a > 0).length")
    page.check('input[name="scope"][value="full"]')
    assert page.evaluate(f"{alpha}.filter(a => a > 0).length") == 0 < dimmed_subtask  # full: nothing outside
    page.check('input[name="scope"][value="subtask"]')

    # snapping: episode 0's gripper events settle at frames 6, 22, 57, 82, 117
    assert d["gripper"]["snap"] == [6, 22, 57, 82, 117]
    assert drag_boundary(page, 1, 30, d["length"]) == 30  # no event within 3 frames: where it was dropped
    assert drag_boundary(page, 1, 20, d["length"]) == 22  # 2 frames from an event: snapped to it
    assert drag_boundary(page, 1, 20, d["length"], shift=True) == 20  # Shift: free
    page.keyboard.press("z")
    assert page.evaluate("Page.edit.starts") == [0, 22, 57, 82]

    page.goto(f"{srv.url}#/episode/1")  # the flagged episode: both attempts and their errors
    page.wait_for_selector('body[data-ready="1"]', timeout=120_000)
    assert page.locator("#status").inner_text() == "flagged"
    raw = page.locator("#annotator-panel pre").last.inner_text()
    assert "attempt 1" in raw and "yellow_mug" in raw and '"flagged": true' in page.locator("#annotator-panel pre").first.inner_text()
    assert not errors, errors
    page.context.close()


# ----------------------------------------------------------------------------- the review file
def test_review_file_versions_and_concurrent_writers(tmp_path):
    path = tmp_path / "review.json"
    assert entry_version(None) == "none" and entry_version({"decision": "accept"}) == entry_version({"decision": "accept"})
    write_review_entry(path, 3, {"decision": "accept"}, expected_version="none")
    with pytest.raises(StaleDecision, match="episode 3 was changed by someone else.*now accept"):
        write_review_entry(path, 3, {"decision": "reject"}, expected_version="none")
    write_review_entry(path, 3, {"decision": "reject"}, expected_version=entry_version({"decision": "accept"}))
    assert read_review(path)["episodes"] == {"3": {"decision": "reject"}}

    def writer(ep: int) -> None:  # many writers of different episodes at once: none is lost
        for k in range(5):
            write_review_entry(path, ep, {"decision": "edit", "starts": [0, k + 1]})

    threads = [threading.Thread(target=writer, args=(ep,)) for ep in range(10, 18)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    eps = read_review(path)["episodes"]
    assert sorted(eps, key=int) == ["3", *map(str, range(10, 18))] and all(eps[str(e)]["starts"] == [0, 5] for e in range(10, 18))
