"""The qc stage's evidence against known faults, and load-time filters (issue 29).

1. The synthetic tabletop with injected faults (``focal-prep demo --kind faults``: idle stretch,
   frozen wrist camera, black frame, timestamp gap, failed episode, state jump; two clean
   episodes) through ``focal-prep run --stage qc``: a table of injected vs found flags.
2. The robosuite demo (manifests/demo/robosuite_sim_events.yaml, nothing injected): its flags.
3. The faults demo's full release: ``ReleaseReader`` rows/s over every row (the baseline) and
   with ``where=`` filters, and the filtered counts.

    MUJOCO_GL=osmesa PYTHONPATH=. python benchmarks/qc_faults.py [--release DIR] [--skip-robosuite]

``--release``: reuse a built faults-demo release (its folder) instead of building one (the
teacher stages take minutes on 2 CPU cores); ``--work DIR`` keeps what the run builds.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from focal_prep.cli import main as cli  # noqa: E402

FILTERS = ["not idle", "success", "not idle and success", 'not flag("frozen") and not flag("black")', "idle_fraction < 0.3 and not idle"]


def qc_json(target: Path) -> dict:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli(["qc", str(target), "--json"]) == 0
    return json.loads(buf.getvalue())


def rows_per_s(release: Path, where: str | None, repeat: int = 5) -> tuple[int, float, float]:
    """(rows, rows/s of reading every selected row with its subtask targets: the best of
    ``repeat`` passes after a warm-up pass, seconds to open the reader and select)."""
    from focal_prep.release import ReleaseReader

    r = ReleaseReader(release, where=where)
    for i in range(len(r)):  # warm-up: the OS page cache and the lazily opened shards
        r[i]
    best, sel_s = 0.0, 0.0
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = ReleaseReader(release, where=where)
        n = len(r)
        t1 = time.perf_counter()
        for i in range(n):
            r[i]
        dt = time.perf_counter() - t1
        best = max(best, n / dt if dt else 0.0)
        sel_s = t1 - t0
    return n, best, sel_s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--release", type=Path)
    ap.add_argument("--skip-robosuite", action="store_true")
    ap.add_argument("--work", type=Path, help="keep the demos and the release here (default: a temporary folder)")
    args = ap.parse_args()
    with (contextlib.nullcontext(str(args.work)) if args.work else tempfile.TemporaryDirectory()) as tmp:
        demo = Path(tmp) / "faults"
        with contextlib.redirect_stdout(io.StringIO()):
            assert cli(["-q", "demo", str(demo), "--kind", "faults", "--size", "64"]) == 0
            t0 = time.perf_counter()
            assert cli(["run", str(demo / "run.yaml"), "--stage", "qc", "--quiet"]) == 0
        qc_s = time.perf_counter() - t0
        injected = {int(k): sorted(v) for k, v in json.loads((demo / "faults.json").read_text())["episodes"].items()}
        found = {e["episode_index"]: sorted(e["qc_flags"]) for e in qc_json(demo / "run.yaml")["episodes"]}
        print(f"1. injected faults vs the qc stage's flags (synthetic tabletop, 64 px, 10 fps; qc stage with its upstream: {qc_s:.1f} s)")
        print(f"  {'episode':>7}  {'injected':22s} {'found':22s} result")
        for e in sorted(injected):
            ok = "ok" if injected[e] == found.get(e) else "MISMATCH"
            print(f"  {e:>7}  {', '.join(injected[e]) or '(clean)':22s} {', '.join(found.get(e, [])) or '-':22s} {ok}")
        n_ok = sum(injected[e] == found.get(e) for e in injected)
        print(f"  {n_ok}/{len(injected)} episodes exactly as injected; faults found {sum(len(set(v) & set(found.get(e, []))) for e, v in injected.items())}"
              f"/{sum(map(len, injected.values()))}; flags on clean episodes {sum(len(found.get(e, [])) for e, v in injected.items() if not v)}")

        if not args.skip_robosuite:
            from focal_prep.config import load_run_config
            from focal_prep.engine import build_plan, run_plan

            cfg = load_run_config(ROOT / "manifests/demo/robosuite_sim_events.yaml").model_copy(update={"output_root": Path(tmp) / "robosuite"})
            assert run_plan(build_plan(cfg, stage="qc"), progress=False).ok
            plan = build_plan(cfg, stage="qc")
            print("2. the robosuite demo (nothing injected): flags per episode")
            for u in plan.units["qc"]:
                q = json.loads((plan.store.unit_dir("qc", u.unit, u.fingerprint) / "qc.json").read_text())
                m = q["measurements"]
                print(f"  episode {u.episode}: flags {q['flags'] or 'none'}; idle frames {m['idle'].get('frames')}, "
                      f"success {(m.get('success') or {}).get('value')}, calibration {(m.get('calibration') or {}).get('source')}")

        rel = args.release
        if rel is None:
            with contextlib.redirect_stdout(io.StringIO()):
                assert cli(["run", str(demo / "run.yaml"), "--quiet"]) == 0
            rel = demo / "out/releases/faults-demo/1"
        from focal_prep.release import ReleaseReader

        full = ReleaseReader(rel, scopes=())
        n_eps = full.episodes.num_rows
        print(f"3. ReleaseReader rows/s on {rel} ({len(full)} rows, {n_eps} episodes; subtask targets; best of 5 after a warm-up)")
        n0, base, _ = rows_per_s(rel, None)
        print(f"  {'where':44s} {'rows':>6} {'episodes':>8} {'rows/s':>9} {'vs all':>7} {'select ms':>9}")
        print(f"  {'(none: every row)':44s} {n0:>6} {n_eps:>8} {base:>9.0f} {1.0:>7.2f} {0.0:>9.1f}")
        for w in FILTERS:
            n, rate, sel = rows_per_s(rel, w)
            r = ReleaseReader(rel, scopes=(), where=w)
            eps = len(set(r.table["episode_index"].take(r.selection).to_pylist()))
            print(f"  {w:44s} {n:>6} {eps:>8} {rate:>9.0f} {rate / base:>7.2f} {sel * 1e3:>9.1f}")


if __name__ == "__main__":
    main()
