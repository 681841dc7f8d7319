"""Which numeric format for release shards? 20k rows of 2048 + 256 float32, 10k random row
reads (one row of each branch per read), each format read the way a training loader would."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

N, DG, DM, READS = 20_000, 2048, 256, 10_000


def main() -> None:
    rng = np.random.default_rng(0)
    g = rng.standard_normal((N, DG), dtype=np.float32)
    m = rng.standard_normal((N, DM), dtype=np.float32)
    idx = rng.integers(0, N, READS)
    results = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        # .npy + memmap (what focal-prep uses)
        t0 = time.perf_counter()
        np.save(d / "g.npy", g), np.save(d / "m.npy", m)
        w = time.perf_counter() - t0
        gm, mm = np.load(d / "g.npy", mmap_mode="r"), np.load(d / "m.npy", mmap_mode="r")
        t0 = time.perf_counter()
        for i in idx:
            a, b = np.array(gm[i]), np.array(mm[i])
        results.append(("npy + memmap", w, time.perf_counter() - t0, (d / "g.npy").stat().st_size + (d / "m.npy").stat().st_size))
        assert np.array_equal(a, g[idx[-1]]) and np.array_equal(b, m[idx[-1]])
        # safetensors (safe_open, get_slice)
        from safetensors import safe_open
        from safetensors.numpy import save_file

        t0 = time.perf_counter()
        save_file({"g": g, "m": m}, str(d / "t.safetensors"))
        w = time.perf_counter() - t0
        t0 = time.perf_counter()
        with safe_open(str(d / "t.safetensors"), framework="np") as f:
            sg, sm = f.get_slice("g"), f.get_slice("m")
            for i in idx:
                a, b = sg[int(i) : int(i) + 1], sm[int(i) : int(i) + 1]
        results.append(("safetensors get_slice", w, time.perf_counter() - t0, (d / "t.safetensors").stat().st_size))
        # Arrow IPC (memory-mapped, fixed-size lists)
        t0 = time.perf_counter()
        tbl = pa.table({"g": pa.FixedSizeListArray.from_arrays(pa.array(g.reshape(-1)), DG), "m": pa.FixedSizeListArray.from_arrays(pa.array(m.reshape(-1)), DM)})
        with pa.OSFile(str(d / "t.arrow"), "wb") as sink, pa.ipc.new_file(sink, tbl.schema) as wr:
            wr.write_table(tbl, max_chunksize=4096)
        w = time.perf_counter() - t0
        t0 = time.perf_counter()
        with pa.memory_map(str(d / "t.arrow")) as src:
            t = pa.ipc.open_file(src).read_all()
            gcol, mcol = t.column("g").combine_chunks(), t.column("m").combine_chunks()
            gv = gcol.values.to_numpy(zero_copy_only=True).reshape(N, DG)
            mv = mcol.values.to_numpy(zero_copy_only=True).reshape(N, DM)
            for i in idx:
                a, b = np.array(gv[i]), np.array(mv[i])
        results.append(("Arrow IPC memory-mapped", w, time.perf_counter() - t0, (d / "t.arrow").stat().st_size))
        # parquet, row by row (the naive way); only 200 reads, scaled
        t0 = time.perf_counter()
        pq.write_table(tbl, d / "t.parquet", row_group_size=1024)
        w = time.perf_counter() - t0
        pf = pq.ParquetFile(d / "t.parquet")
        t0 = time.perf_counter()
        for i in idx[:200]:
            rg = int(i) // 1024
            pf.read_row_group(rg).slice(int(i) % 1024, 1)
        per = (time.perf_counter() - t0) / 200
        results.append(("parquet row by row (scaled from 200)", w, per * READS, (d / "t.parquet").stat().st_size))
    base = results[0][2]
    print(f"{N} rows x ({DG} + {DM}) float32, {READS} random row reads (both branches per read)")
    print(f"{'format':40s} {'write s':>8s} {'read s':>8s} {'vs npy':>7s} {'MB':>7s}")
    for name, w, r, size in results:
        print(f"{name:40s} {w:8.2f} {r:8.3f} {r / base:7.1f} {size / 1e6:7.1f}")


if __name__ == "__main__":
    main()
