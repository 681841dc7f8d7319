"""The real teacher kinds (``vggt``, ``track4world``) built by the factories and run through
``focal-prep run`` as a user runs them, with stand-ins of the upstream code written by the
tests (``tests/teacher_standins.py``: same module layout, constructor keywords, state-dict
keys and return values; small sizes), on the synthetic demo, with the network blocked.

Every call that could hang (a model build re-entering a lock, a CLI run) runs in a thread
with a generous bound: a hang fails its test instead of stalling CI.
"""

from __future__ import annotations

import hashlib
import json
import socket
import sys
import threading
from pathlib import Path
from typing import Any, Callable

import pytest
import torch
import yaml

from focal_prep import cli
from focal_prep.config import Track4WorldTeacherParams, VGGTTeacherParams
from focal_prep.engine import models

from .conftest import copy_demo
from .teacher_standins import convnext_state_file, save_vggt_checkpoint, write_track4world_checkout, write_vggt_package

BOUND_S = 300  # far above any honest run on a loaded 2-core machine; only a hang reaches it


def within(seconds: float, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a daemon thread; a call still running after ``seconds`` fails the test."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = fn(*args)
        except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
            box["error"] = e

    th = threading.Thread(target=target, daemon=True, name=f"bounded-{getattr(fn, '__name__', 'call')}")
    th.start()
    th.join(seconds)
    if th.is_alive():
        pytest.fail(f"{getattr(fn, '__name__', fn)} did not return within {seconds} s: a deadlock or a hang", pytrace=False)
    if "error" in box:
        raise box["error"]
    return box.get("value")


class NoNetwork:
    """Every outgoing connection (and name lookup) raises, in this process, while active."""

    def __init__(self) -> None:
        self.attempts: list[str] = []

    def _refuse(self, what: str) -> Callable[..., Any]:
        def refuse(*args: Any, **kwargs: Any) -> Any:
            self.attempts.append(f"{what}{args[1:] if what.startswith('socket.') else args}")
            raise OSError(f"network blocked by the test ({what})")

        return refuse

    def __enter__(self) -> "NoNetwork":
        self._saved = (socket.socket.connect, socket.socket.connect_ex, socket.getaddrinfo, socket.create_connection)
        socket.socket.connect = self._refuse("socket.connect")  # type: ignore[method-assign]
        socket.socket.connect_ex = self._refuse("socket.connect_ex")  # type: ignore[method-assign]
        socket.getaddrinfo = self._refuse("getaddrinfo")  # type: ignore[assignment]
        socket.create_connection = self._refuse("create_connection")  # type: ignore[assignment]
        return self

    def __exit__(self, *exc: Any) -> None:
        socket.socket.connect, socket.socket.connect_ex, socket.getaddrinfo, socket.create_connection = self._saved  # type: ignore[method-assign]


def _purge(*names: str) -> None:
    for m in [m for m in sys.modules if m.split(".")[0] in names]:
        del sys.modules[m]


@pytest.fixture(scope="module")
def standins(tmp_path_factory):
    """The stand-in ``vggt`` package on sys.path with a checkpoint, and a Track4World checkout,
    checkpoint and DA3 snapshot; an empty torch hub cache (nothing pre-downloaded)."""
    import os

    root = tmp_path_factory.mktemp("standins")
    site = write_vggt_package(root / "site")
    vggt_ckpt = save_vggt_checkpoint(site, root / "vggt_model.pt")
    repo, t4w_ckpt, da3 = write_track4world_checkout(root / "t4w")
    old_home = os.environ.get("TORCH_HOME")
    os.environ["TORCH_HOME"] = str(root / "empty_torch_home")
    _purge("vggt", "track4world")
    sys.path.insert(0, str(site))
    models.clear_models()
    yield {"root": root, "site": site, "vggt_ckpt": vggt_ckpt, "repo": repo, "t4w_ckpt": t4w_ckpt, "da3": da3}
    sys.path.remove(str(site))
    for p in (str(repo), str(repo / "utils3d")):
        while p in sys.path:
            sys.path.remove(p)
    _purge("vggt", "track4world")
    models.clear_models()
    if old_home is None:
        os.environ.pop("TORCH_HOME", None)
    else:
        os.environ["TORCH_HOME"] = old_home


# ----------------------------------------------------------------------------- shared_model


def test_shared_model_builds_nested_components_and_each_key_once():
    models.clear_models()
    built: list[str] = []

    def outer() -> str:  # a teacher adapter asking for its model inside its own build
        built.append("outer")
        return "teacher(" + models.shared_model({"inner": 1}, lambda: built.append("inner") or "model") + ")"

    assert within(60, models.shared_model, {"outer": 1}, outer) == "teacher(model)"
    assert models.shared_model({"outer": 1}, outer) == "teacher(model)" and built == ["outer", "inner"]

    gate = threading.Event()
    calls: list[int] = []

    def slow() -> int:
        calls.append(1)
        gate.wait(30)
        return 7

    results: list[int] = []
    threads = [threading.Thread(target=lambda: results.append(models.shared_model({"slow": 1}, slow))) for _ in range(4)]
    for th in threads:
        th.start()
    gate.set()
    for th in threads:
        th.join(60)
    assert results == [7, 7, 7, 7] and calls == [1]  # one build; the others waited for it

    def itself() -> Any:
        return models.shared_model({"loop": 1}, itself)

    with pytest.raises(RuntimeError, match="asked for the same component again"):
        within(60, models.shared_model, {"loop": 1}, itself)

    def broken() -> Any:
        raise ValueError("no weights")

    with pytest.raises(ValueError):
        models.shared_model({"broken": 1}, broken)
    assert models.shared_model({"broken": 1}, lambda: "second try") == "second try"  # a failed build caches nothing
    models.clear_models()


def test_factories_build_the_real_kinds_with_no_model_injected(standins):
    """Regression (issue 23): make_*_teacher held shared_model's global lock while the adapter
    called shared_model again for its model: the first real unit hung forever."""
    from focal_prep.teachers import make_geometry_teacher, make_motion_teacher

    models.clear_models()
    before = dict(models.BUILDS)
    geo = within(BOUND_S, make_geometry_teacher, VGGTTeacherParams(checkpoint=standins["vggt_ckpt"], device="cpu"))
    assert type(geo.model).__module__ == "vggt.models.vggt" and geo.model.camera_head is None  # the stand-in VGGT, heads dropped
    assert Path(sys.modules["vggt"].__file__).is_relative_to(standins["site"])
    mot = within(BOUND_S, make_motion_teacher, Track4WorldTeacherParams(
        repo=standins["repo"], checkpoint=standins["t4w_ckpt"], da3_snapshot=standins["da3"], device="cpu"))
    assert type(mot.model).__module__ == "track4world.nets.model"
    assert within(BOUND_S, make_geometry_teacher, VGGTTeacherParams(checkpoint=standins["vggt_ckpt"], device="cpu")) is geo  # cached
    new = {k: v - before.get(k, 0) for k, v in models.BUILDS.items() if v != before.get(k, 0)}
    assert sorted(k.split(":")[0] for k in new) == ["geometry_teacher", "motion_teacher", "teacher", "teacher"]  # adapter + model, each once
    assert all(v == 1 for v in new.values())


# ----------------------------------------------------------------------------- Track4World without network


def _t4w_params(standins: dict, **kw: Any) -> Track4WorldTeacherParams:
    return Track4WorldTeacherParams(repo=standins["repo"], checkpoint=standins["t4w_ckpt"], da3_snapshot=standins["da3"], device="cpu", **kw)


def test_track4world_loads_with_the_network_blocked(standins):
    """Upstream's model builds torchvision's convnext_tiny with pretrained weights (torch.hub)
    and DA3 by hub name; the stand-in does the same. With sockets blocked and an empty hub
    cache the adapter loads everything from the local paths."""
    from focal_prep.teachers.track4world import load_track4world

    with NoNetwork() as net:
        model = within(BOUND_S, load_track4world, _t4w_params(standins), "cpu")
    assert net.attempts == []
    sd = torch.load(standins["t4w_ckpt"], weights_only=True)
    for k in ("ctx_encoder.features.0.0.weight", "backbone.patch.weight", "flow_aggregator3d.global_blocks.3.mix.weight"):
        torch.testing.assert_close(model.state_dict()[k], sd[k], rtol=0, atol=0)

    # the stand-in really reaches for the network when asked the upstream way: the guard is not vacuous
    _purge("track4world")
    sys.path.insert(0, str(standins["repo"]))
    try:
        from unittest import mock

        import torchvision.models.convnext as tv_convnext

        import track4world.nets.blocks as blocks

        # torchvision builds its 28M-parameter convnext_tiny before fetching the weights: a small module instead
        with NoNetwork() as net, pytest.raises(Exception), mock.patch.object(tv_convnext, "ConvNeXt", lambda *a, **k: torch.nn.Linear(1, 1)):
            blocks.ConvNeXt([blocks.CNBlockConfig(4, 8, 1, True), blocks.CNBlockConfig(8, None, 1, False)], init_weights=True)
        assert net.attempts, "torchvision's pretrained download did not try to connect"
    finally:
        sys.path.remove(str(standins["repo"]))
        _purge("track4world")


def test_track4world_convnext_from_a_local_file_or_a_named_error(standins, tmp_path):
    from focal_prep.teachers.track4world import ConvNeXtWeightsMissing, load_track4world

    repo, ckpt, da3 = write_track4world_checkout(tmp_path / "no_ctx", ctx_weights=False)
    params = Track4WorldTeacherParams(repo=repo, checkpoint=ckpt, da3_snapshot=da3, device="cpu")
    with NoNetwork(), pytest.raises(ConvNeXtWeightsMissing, match="convnext_weights.*convnext_tiny"):
        load_track4world(params, "cpu")
    _purge("track4world")
    local = convnext_state_file(repo, tmp_path / "convnext_tiny-983f1562.pth")
    with NoNetwork() as net:
        model = load_track4world(params.model_copy(update={"convnext_weights": local}), "cpu")
    assert net.attempts == []
    src = torch.load(local, weights_only=True)
    torch.testing.assert_close(model.ctx_encoder.features[0][0].weight, src["features.0.0.weight"], rtol=0, atol=0)
    want = torch.nn.functional.interpolate(src["features.4.1.weight"], (3, 3), mode="bicubic", align_corners=True) * (4 / 9.0)
    torch.testing.assert_close(model.ctx_encoder.features[4][1].weight, want)  # upstream's 2x2 -> dilated 3x3 conversion
    from focal_prep.teachers.track4world import Track4WorldMotionTeacher

    assert Track4WorldMotionTeacher.describe(params) == Track4WorldMotionTeacher.describe(params.model_copy(update={"convnext_weights": local}))
    _purge("track4world")
    for p in (str(repo), str(repo / "utils3d")):
        while p in sys.path:
            sys.path.remove(p)


# ----------------------------------------------------------------------------- focal-prep run, verify, audit


@pytest.fixture(scope="module")
def real_release(standins, demo_src, tmp_path_factory):
    """``focal-prep run`` of the synthetic demo with geometry ``vggt`` and motion
    ``track4world`` (the stand-ins), network blocked; then (config, release, run report)."""
    root = tmp_path_factory.mktemp("real_e2e")
    cfg = copy_demo(demo_src, root / "demo", **{
        "stages.geometry.teacher": {"kind": "vggt", "checkpoint": str(standins["vggt_ckpt"]), "batch_frames": 4, "prepare_workers": 2},
        "stages.motion.teacher": {"kind": "track4world", "repo": str(standins["repo"]), "checkpoint": str(standins["t4w_ckpt"]),
                                  "da3_snapshot": str(standins["da3"]), "prepare_workers": 2},
        "stages.geometry.audit.rows": [[0, 5], [1, 0]],
        "stages.motion.audit.rows": [[0, 3]],
        # fewer, shorter clips than the demo's (H 10, K 10: 73 clips of 11 frames at 640x640) keep the test short
        "horizon": 30, "clip_frames": 2,
    })
    models.clear_models()
    with NoNetwork() as net:
        rc = within(BOUND_S, cli.main, ["run", str(cfg), "--quiet"])
    assert rc == 0
    assert net.attempts == []
    out = yaml.safe_load(cfg.read_text())["output_root"]
    return cfg, cfg.parent / out / "releases" / "synthetic-demo" / "1"


def test_cli_run_with_vggt_and_track4world_verifies(real_release, capsys):
    cfg, release = real_release
    assert within(BOUND_S, cli.main, ["verify", str(release), "--config", str(cfg)]) == 0
    man = json.loads((release / "manifest.json").read_text())
    text = json.dumps(man)
    assert "facebookresearch/vggt VGGT-1B aggregator" in text and "TencentARC/Track4World (DA3 variant)" in text
    assert "not VGGT" not in text and "not Track4World" not in text  # no reference teacher in this release
    vggt_sha = hashlib.sha256(Path(yaml.safe_load(cfg.read_text())["stages"]["geometry"]["teacher"]["checkpoint"]).read_bytes()).hexdigest()
    assert vggt_sha in text  # the checkpoint's SHA-256 is the provenance of the geometry targets


def test_cli_audit_reruns_the_real_teachers_and_matches(real_release, capsys):
    cfg, release = real_release
    capsys.readouterr()
    with NoNetwork():
        rc = within(BOUND_S, cli.main, ["audit", str(release), str(cfg), "--json"])
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["ok"], report["text"]
    rows = sorted((r["branch"], r["episode"], r["frame"]) for r in report["rows"])
    assert rows == [("geometry", 0, 5), ("geometry", 1, 0), ("motion", 0, 3)]  # the real teachers re-ran on each
    assert all(r["ok"] and r["teacher_rtol"] == 1e-5 for r in report["rows"])  # fp32 on CPU
