"""Ctrl-C during ``focal-prep run --workers 2`` on the robosuite demo: how long the run takes
to stop, what it leaves, and whether a rerun finishes with the same bytes as a clean run.

1. a clean run (``--workers 2``): the reference release (then its output root is deleted:
   the manifest records the resolved config, output root included);
2. the same command again; once its teachers are running (a geometry or motion
   unit is being written), SIGINT to its process group, as a terminal's Ctrl-C does; the time from
   the signal to its exit, its exit code, the worker processes left;
3. a rerun of the same command: its wall time, and whether its release is byte-identical
   to the reference.

    python benchmarks/ctrl_c.py [--workers 2] [--after 0]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}


def run_cmd(cfg: Path, workers: int, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "focal_prep.cli", "run", str(cfg), "--workers", str(workers), "--quiet"],
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def release_digest(out: Path) -> str:
    rel = out / "releases" / "robosuite-demo" / "1"
    h = hashlib.sha256()
    for p in sorted(rel.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(rel)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def children(pid: int) -> int:
    out = subprocess.run(["pgrep", "-g", str(pid)], capture_output=True, text=True).stdout.split()
    return len(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--after", type=float, default=0.0, help="seconds to wait after the first teacher unit started")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    raw = yaml.safe_load((ROOT / "manifests/demo/robosuite.yaml").read_text())
    raw["output_root"] = str(tmp / "out")
    cfg = ROOT / "manifests/demo" / f".bench-ctrlc-{os.getpid()}.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    cfgs = {"clean": cfg, "interrupted": cfg}
    try:
        t0 = time.perf_counter()
        p = run_cmd(cfgs["clean"], args.workers)
        out = p.communicate()[0]
        assert p.returncode == 0, out
        t_clean = time.perf_counter() - t0
        ref = release_digest(tmp / "out")
        shutil.rmtree(tmp / "out")

        p = run_cmd(cfgs["interrupted"], args.workers, start_new_session=True)
        cache = tmp / "out" / "cache"
        while p.poll() is None and not (list(cache.glob("geometry/*/.tmp-*")) or list(cache.glob("motion/*/.tmp-*"))):
            time.sleep(0.05)
        time.sleep(args.after)
        t0 = time.perf_counter()
        os.killpg(p.pid, signal.SIGINT)
        out = p.communicate()[0]
        t_stop = time.perf_counter() - t0
        time.sleep(0.5)
        left = children(p.pid)
        tmps = len(list(cache.rglob(".tmp-*")))
        t0 = time.perf_counter()
        r = run_cmd(cfgs["interrupted"], args.workers)
        out2 = r.communicate()[0]
        assert r.returncode == 0, out2
        t_rerun = time.perf_counter() - t0
        same = release_digest(tmp / "out") == ref
        print(f"robosuite demo, --workers {args.workers}; {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
        print(f"  clean run                   {t_clean:7.2f} s   release sha256 {ref[:12]}")
        print(f"  SIGINT -> exit              {t_stop:7.2f} s   exit code {p.returncode}   processes left {left}   temporaries left {tmps}")
        print(f"  rerun                       {t_rerun:7.2f} s   same release bytes as the clean run: {same}")
        if p.returncode != 130 or not same:
            print(out[-3000:])
            keep = Path(tempfile.mkdtemp(prefix="ctrlc-kept-"))
            shutil.copytree(tmp, keep, dirs_exist_ok=True)
            print(f"outputs kept in {keep}")
            raise SystemExit(1)
    finally:
        cfg.unlink(missing_ok=True)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
