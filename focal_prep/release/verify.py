"""``focal-prep verify``: re-derive everything in a release that can be re-derived without a
teacher (SPEC 8) and report each check by name.

Checks: schema; manifest digest; every file's size and SHA-256; shard shapes, dtypes and row
ranges; finiteness; exactly one row per source frame with the right global index; invalid
rows all zero; validity against the stored mask masses and the clip schedule; counts; the
statistics re-derived from the stored rows; with ``--config``, the stage fingerprints
against a fresh plan of that config.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from ..hashing import sha256_file, sha256_json
from ..math.schedule import clip_frames
from ..math.stats import Moments, finalize
from .layout import (BRANCH_DIMS, EPISODES, MANIFEST, OLDER_SCHEMAS, READABLE_SCHEMAS, ROWS, SCHEMA_VERSION, SCOPES, STATS,
                     episode_fingerprints_digest, fingerprint_column)
from .schema import schema_errors

DIGEST_FIELD = "manifest_digest"


def manifest_digest(manifest: dict[str, Any]) -> str:
    """SHA-256 of the canonical manifest without its digest field: any edit shows."""
    return sha256_json({k: v for k, v in manifest.items() if k != DIGEST_FIELD})


@dataclass
class Check:
    name: str
    ok: bool
    detail: str = ""


@dataclass
class VerifyReport:
    path: str
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c.ok for c in self.checks)

    def add(self, name: str, ok: bool, detail: str = "") -> bool:
        self.checks.append(Check(name, bool(ok), detail))
        return bool(ok)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    def to_json(self) -> dict[str, Any]:
        return {"release": self.path, "ok": self.ok, "checks": [c.__dict__ for c in self.checks]}

    def describe(self) -> str:
        lines = [f"verify {self.path}: {'OK' if self.ok else 'FAILED'} ({sum(c.ok for c in self.checks)}/{len(self.checks)} checks passed)"]
        for c in self.checks:
            lines.append(f"  [{'ok' if c.ok else 'FAIL'}] {c.name}" + (f": {c.detail}" if c.detail else ""))
        return "\n".join(lines)


def verify_release(path: Path, config: str | Path | None = None, stats_rtol: float = 1e-6) -> VerifyReport:
    root = path.parent if path.name == MANIFEST else path
    rep = VerifyReport(str(root))
    mpath = root / MANIFEST
    if not rep.add("manifest exists", mpath.exists(), str(mpath)):
        return rep
    try:
        man = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        rep.add("manifest is JSON", False, str(e))
        return rep
    found = man.get("schema_version") if isinstance(man, dict) else None
    if found not in READABLE_SCHEMAS:
        why = (f"{found} is an older release layout (per-episode provenance inside manifest.json); this focal-prep reads {SCHEMA_VERSION}: "
               "verify it with the focal-prep version that wrote it (manifest code.focal_prep), or rebuild the release"
               if found in OLDER_SCHEMAS else f"{found!r} is not a release schema this focal-prep knows (it reads {SCHEMA_VERSION})")
        rep.add("manifest schema version", False, why)
        return rep
    errs = schema_errors({k: v for k, v in man.items() if k != DIGEST_FIELD})
    if not rep.add("manifest matches schema", not errs, "; ".join(errs[:5])):
        return rep
    rep.add("manifest digest", man.get(DIGEST_FIELD) == manifest_digest(man),
            "the manifest was edited after it was written" if man.get(DIGEST_FIELD) != manifest_digest(man) else "")
    rep.add("config hash", sha256_json(man["config"]) == man["config_sha256"], "recorded config does not match config_sha256" if sha256_json(man["config"]) != man["config_sha256"] else "")

    # ------------------------------------------------------------ files
    files_ok = True
    for f in [man["rows"], man["episodes"], man["statistics_file"], *([man["card"]] if "card" in man else []), *man["shards"]]:
        p = root / f["path"]
        if not p.exists():
            files_ok = rep.add(f"file {f['path']}", False, "missing") and files_ok
            continue
        size = p.stat().st_size
        if size != f["bytes"]:
            files_ok = rep.add(f"file {f['path']}", False, f"{size} bytes, manifest says {f['bytes']} (truncated or replaced)") and files_ok
            continue
        digest = sha256_file(p)
        files_ok = rep.add(f"file {f['path']}", digest == f["sha256"], "" if digest == f["sha256"] else f"SHA-256 {digest[:12]} != manifest {f['sha256'][:12]} (corrupted, or from another release)") and files_ok
    listed = {f["path"] for f in [man["rows"], man["episodes"], man["statistics_file"], *man["shards"]]} | {MANIFEST}
    if "card" in man:
        listed.add(man["card"]["path"])
    extra = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and str(p.relative_to(root)) not in listed)
    rep.add("no files the manifest does not list", not extra, f"{len(extra)} unlisted: {', '.join(extra[:5])}" if extra else "")
    # ------------------------------------------------------------ rows (numeric columns as NumPy; strings stay Arrow)
    if not files_ok and not ((root / ROWS).exists() and (root / EPISODES).exists()):
        return rep
    try:
        table = pq.read_table(root / ROWS, columns=[c for c in ROW_COLUMNS if c not in ("split", "task")], memory_map=True)
        text = pq.read_table(root / ROWS, columns=["split", "task"], memory_map=True)
    except Exception as e:  # a damaged or foreign table
        rep.add(f"{ROWS} readable", False, f"{type(e).__name__}: {e}")
        return rep
    cols = {c: table[c].to_numpy(zero_copy_only=False) for c in ROW_COLUMNS if not c.startswith(("geometry_view", "split", "task"))}
    n = table.num_rows
    # ------------------------------------------------------------ episodes.parquet (row group by row group), against the rows
    eps = _check_episodes(rep, root, man, cols, text)  # runs even when a hash failed, to name the episode
    if not files_ok or eps is None:
        return rep
    rep.add("row count", n == man["rows"]["count"] == man["counts"]["rows"], f"table {n}, manifest {man['rows']['count']}/{man['counts']['rows']}")
    _check_row_coverage(rep, eps, cols)

    # ------------------------------------------------------------ shards
    targets: dict[tuple[str, str], list[tuple[int, int, Path]]] = {}  # shard by shard: memory stays at one shard
    for b, dim in BRANCH_DIMS.items():
        for s in SCOPES:
            shards = sorted((x for x in man["shards"] if x["branch"] == b and x["scope"] == s), key=lambda x: x["row_start"])
            pos, parts, ok, why = 0, [], True, ""
            for sh in shards:
                arr = np.load(root / sh["path"], mmap_mode="r")
                if sh["row_start"] != pos:
                    ok, why = False, f"{sh['path']} starts at row {sh['row_start']}, expected {pos}"
                    break
                if list(arr.shape) != sh["shape"] or arr.shape != (sh["row_stop"] - sh["row_start"], dim) or arr.dtype != np.float32:
                    ok, why = False, f"{sh['path']} is {arr.dtype}{list(arr.shape)}, expected float32[{sh['row_stop'] - sh['row_start']}, {dim}]"
                    break
                parts.append((sh["row_start"], sh["row_stop"], root / sh["path"]))
                del arr
                pos = sh["row_stop"]
            if ok and pos != n:
                ok, why = False, f"shards cover {pos} rows, the table has {n}"
            if rep.add(f"shards {b}/{s}: shapes, dtype, row ranges", ok, why):
                targets[(b, s)] = parts
    if len(targets) != len(BRANCH_DIMS) * len(SCOPES):
        return rep

    # ------------------------------------------------------------ values
    geo_view_mass = {s: _list_col(table, f"geometry_view_mass_{s}") for s in SCOPES}
    geo_view_valid = {s: _list_col(table, f"geometry_view_valid_{s}") for s in SCOPES}
    H, K = man["targets"]["motion"]["horizon"], man["targets"]["motion"]["clip_frames"]
    ep_col, fr_col = cols["episode_index"], cols["frame_index"]
    # a clip is complete when its last frame t + round(K*H/K) = t + H exists: frame < length - H
    row_len = _per_row(eps["episode_index"], eps["length"], ep_col)
    last = max(clip_frames(0, H, K))
    expect_complete = (fr_col >= 0) & (fr_col + last < row_len) & ~cols["excluded"].astype(bool)  # an excluded episode has no clips
    rep.add("clip schedule", np.array_equal(cols["motion_clip_complete"].astype(bool), expect_complete),
            f"{int((cols['motion_clip_complete'].astype(bool) != expect_complete).sum())} rows disagree with t + round(k*H/K) < length")
    excluded = cols["excluded"].astype(bool)
    train_eps = eps["episode_index"][eps["train"]]
    in_train = np.isin(ep_col, train_eps)
    moments: dict[tuple[str, str], Moments] = {}
    for b in BRANCH_DIMS:
        for s in SCOPES:
            valid = cols[f"{b}_valid_{s}"].astype(bool)
            finite = np.ones(n, bool)
            nz = np.zeros(n, bool)
            m = Moments.empty(BRANCH_DIMS[b])
            for start, stop, path in targets[(b, s)]:
                for a, chunk in _shard_chunks(path, BRANCH_DIMS[b]):  # bounded chunks of one shard
                    r0 = start + a
                    r1 = r0 + len(chunk)
                    finite[r0:r1] = np.isfinite(chunk).all(axis=1)
                    nz[r0:r1] = np.any(chunk != 0, axis=1)
                    sel = in_train[r0:r1] & valid[r0:r1]
                    if sel.any():
                        m = m.merge(Moments.of(chunk[sel]))
            moments[(b, s)] = m
            rep.add(f"{b}/{s}: finite", finite.all(), _rows_detail(cols, ~finite))
            rep.add(f"{b}/{s}: invalid rows are exact zeros", not np.any(nz & ~valid), _rows_detail(cols, nz & ~valid))
            if b == "geometry":
                vm, vv = geo_view_mass[s], geo_view_valid[s]
                rule = (vm > 0).any(axis=1) & ~excluded
                ok = np.array_equal(vv, vm > 0) and np.array_equal(valid, rule)
                bad = (valid != rule) | np.any(vv != (vm > 0), axis=1)
                rep.add(f"geometry/{s}: validity = some view has mask mass", ok, _rows_detail(cols, bad))
            else:
                rule = (cols[f"motion_mass_{s}"] > 0) & expect_complete & ~excluded
                rep.add(f"motion/{s}: validity = mask mass and complete clip", np.array_equal(valid, rule), _rows_detail(cols, valid != rule))
            count = int(valid.sum())
            rep.add(f"{b}/{s}: valid count", count == man["counts"][b][s], f"rows say {count}, manifest {man['counts'][b][s]}")

    # ------------------------------------------------------------ statistics
    with np.load(root / STATS) as z:
        stats = {k: z[k] for k in z.files}
    want = man["statistics"]["train_episodes"]
    got = {"count": int(len(train_eps)), "digest": episode_fingerprints_digest((e, "train") for e in train_eps)}
    rep.add("statistics: train episodes", got == want, "" if got == want else
            f"statistics used {want['count']} episodes, {EPISODES} has {got['count']} non-excluded train episodes" + (" (same count, other episodes)" if got["count"] == want["count"] else ""))
    floor = man["statistics"]["std_floor"]
    for b in BRANCH_DIMS:
        for s in SCOPES:
            m = moments[(b, s)]
            info = man["statistics"]["branches"][b][s]
            mean_s, std_s = stats.get(f"{b}|{s}|mean"), stats.get(f"{b}|{s}|std")
            if mean_s is None or std_s is None:
                rep.add(f"statistics {b}/{s}", False, "missing from stats.npz")
                continue
            if m.count == 0:
                ok = info["count"] == 0 and np.all(mean_s == 0) and np.all(std_s == 1)
                rep.add(f"statistics {b}/{s}", ok, "no valid train rows" + ("" if ok else ": stored statistics are not the neutral 0/1"))
                continue
            f = finalize(m, floor)
            ok_mean = np.allclose(mean_s, f["mean"], rtol=stats_rtol, atol=1e-9)
            ok_std = np.allclose(std_s, f["std"], rtol=stats_rtol, atol=1e-9)
            ok = ok_mean and ok_std and info["count"] == m.count and info["floored_dims"] == f["floored_dims"]
            detail = "" if ok else (f"mean off by {np.abs(mean_s - f['mean']).max():.3g}, std off by {np.abs(std_s - f['std']).max():.3g}, "
                                    f"count {info['count']} vs {m.count}, floored {len(info['floored_dims'])} vs {len(f['floored_dims'])}")
            rep.add(f"statistics {b}/{s} re-derived", ok, detail)

    if found == SCHEMA_VERSION:  # @3: quality columns and calibration (an @2 release has none)
        from .verify_quality import check_quality

        check_quality(rep, root, man)
    if config is not None:
        _check_fingerprints(rep, man, Path(config))
    return rep


CHUNK_ROWS = 512  # target rows per step of the value checks (512 x 2048 float64 = 8 MB per temporary)
ROW_COLUMNS = ["episode_index", "frame_index", "index", "split", "excluded", "task", "motion_clip_complete",
               *[f"{b}_{k}_{s}" for s in SCOPES for b, k in (("geometry", "valid"), ("motion", "valid"), ("motion", "mass"))],
               *[f"geometry_view_{k}_{s}" for s in SCOPES for k in ("valid", "mass")]]


def _shard_chunks(path: Path, dim: int):
    """(row offset, rows) of a shard, CHUNK_ROWS at a time, by plain reads: a memory map would
    keep every page it touched resident, i.e. the whole shard."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(f)
        a = 0
        while a < shape[0]:
            chunk = np.fromfile(f, dtype=dtype, count=min(CHUNK_ROWS, shape[0] - a) * dim).reshape(-1, dim)
            yield a, chunk
            a += len(chunk)


def _per_row(keys: np.ndarray, values: np.ndarray, ep_col: np.ndarray, missing: int = -1) -> np.ndarray:
    """values[k] for each row's episode (keys sorted); ``missing`` where the episode is unknown."""
    if not len(ep_col):
        return np.zeros(0, np.int64)
    pos = np.clip(np.searchsorted(keys, ep_col), 0, max(len(keys) - 1, 0))
    known = (keys[pos] == ep_col) if len(keys) else np.zeros(len(ep_col), bool)
    return np.where(known, values[pos] if len(keys) else missing, missing)


def _check_episodes(rep: VerifyReport, root: Path, man: dict[str, Any], cols: dict[str, np.ndarray], text) -> dict[str, np.ndarray] | None:
    """episodes.parquet, one row group at a time: its schema and order, the per-episode stage
    fingerprints against the manifest's digests, exclusions and split counts against the
    manifest, and length, global start, split, task and exclusion against rows.parquet.
    Returns the NumPy columns the row checks need (3 integers and 2 flags per episode)."""
    import pyarrow.compute as pc

    path = root / EPISODES
    try:
        pf = pq.ParquetFile(path)
    except Exception as e:
        rep.add(f"{EPISODES} readable", False, f"{type(e).__name__}: {e}")
        return None
    per_ep = {k: v for k, v in man["stage_fingerprints"].items() if isinstance(v, dict)}
    need = ["episode_index", "length", "global_from", "split", "task", "excluded", *[v["episodes_column"] for v in per_ep.values()]]
    missing = [c for c in need if c not in pf.schema_arrow.names]
    if not rep.add(f"{EPISODES}: columns", not missing, f"missing {missing}" if missing else ""):
        return None
    digests = {k: hashlib.sha256() for k in per_ep}
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("episode_index", "length", "global_from", "excluded", "train")}
    problems: list[str] = []
    splits: dict[str, dict[str, int]] = {}
    excluded_found: dict[str, str] = {}
    ep_col = cols["episode_index"].astype(np.int64)
    prev = -1
    for g in range(pf.num_row_groups):
        t = pf.read_row_group(g, columns=need)
        idx = t["episode_index"].to_numpy().astype(np.int64)
        length = t["length"].to_numpy().astype(np.int64)
        gfrom = t["global_from"].to_numpy().astype(np.int64)
        exc = t["excluded"].is_valid().to_numpy(zero_copy_only=False)
        order = np.diff(np.concatenate([[prev], idx]))
        if len(idx) and (order <= 0).any():
            problems.append(f"episode {int(idx[np.argmax(order <= 0)])}: episodes are not in increasing order (or repeated)")
        prev = int(idx[-1]) if len(idx) else prev
        for stage, h in digests.items():
            for e, fp in zip(idx.tolist(), t[per_ep[stage]["episodes_column"]].to_pylist()):
                if fp is not None:  # an episode the stage has no unit for
                    h.update(f"{e}:{fp}\n".encode())
        for e, why in zip(idx[exc].tolist(), t["excluded"].filter(t["excluded"].is_valid()).to_pylist()):
            excluded_found[str(e)] = why
        for sp, c in zip(*pc.value_counts(t["split"]).flatten()):
            splits.setdefault(sp.as_py(), {"episodes": 0, "rows": 0})["episodes"] += c.as_py()
        for sp in splits:
            splits[sp]["rows"] += int(length[pc.equal(t["split"], sp).to_numpy(zero_copy_only=False)].sum())
        # against rows.parquet (sorted by episode): rows per episode, first global index, split, task, exclusion
        lo, hi = np.searchsorted(ep_col, idx, "left"), np.searchsorted(ep_col, idx, "right")
        bad = np.nonzero(hi - lo != length)[0]
        if bad.size:
            j = bad[0]
            problems.append(f"episode {int(idx[j])}: length {int(length[j])}, {ROWS} has {int(hi[j] - lo[j])} rows ({bad.size} episodes disagree)")
        has = np.nonzero(hi > lo)[0]
        if has.size:
            first = lo[has]
            if (cols["index"][first] != gfrom[has]).any():
                j = has[np.argmax(cols["index"][first] != gfrom[has])]
                problems.append(f"episode {int(idx[j])}: global_from {int(gfrom[j])}, its first row in {ROWS} has index {int(cols['index'][lo[j]])}")
            if (cols["excluded"][first].astype(bool) != exc[has]).any():
                j = has[np.argmax(cols["excluded"][first].astype(bool) != exc[has])]
                problems.append(f"episode {int(idx[j])}: excluded is {'set' if exc[j] else 'empty'}, {ROWS} says {'excluded' if not exc[j] else 'not excluded'}")
            span = np.arange(lo[has[0]], hi[has[-1]])
            owner = np.searchsorted(hi[has], span, "right")  # each row -> its episode in this group
            for c in ("split", "task"):
                mine = t[c].take(pa_array(has[owner]))
                theirs = text[c].take(pa_array(span))
                diff = pc.invert(pc.fill_null(pc.equal(mine, theirs), False)).to_numpy(zero_copy_only=False)
                if diff.any():
                    j = has[owner[np.argmax(diff)]]
                    problems.append(f"episode {int(idx[j])}: {c} {t[c][int(j)].as_py()!r}, {ROWS} says {theirs[int(np.argmax(diff))].as_py()!r}")
        out["episode_index"].append(idx)
        out["length"].append(length)
        out["global_from"].append(gfrom)
        out["excluded"].append(exc)
        out["train"].append(pc.equal(t["split"], "train").to_numpy(zero_copy_only=False) & ~exc)
    arrays = {k: np.concatenate(v) if v else np.zeros(0, bool if k in ("excluded", "train") else np.int64) for k, v in out.items()}
    rep.add(f"{EPISODES}: episode count", len(arrays["episode_index"]) == man["episodes"]["count"],
            f"{len(arrays['episode_index'])} episodes, manifest says {man['episodes']['count']}")
    rep.add(f"{EPISODES}: agrees with {ROWS}", not problems, "; ".join(problems[:5]))
    bad_fp = [s for s, h in digests.items() if h.hexdigest() != per_ep[s]["digest"]]
    rep.add(f"{EPISODES}: per-episode stage fingerprints", not bad_fp, f"{', '.join(bad_fp)}: column differs from the manifest's digest" if bad_fp else "")
    rep.add(f"{EPISODES}: exclusions", excluded_found == man["excluded_episodes"],
            "" if excluded_found == man["excluded_episodes"] else
            f"episodes {sorted(set(excluded_found.items()) ^ set(man['excluded_episodes'].items()))[:5]} differ from the manifest's excluded_episodes")
    splits = dict(sorted(splits.items()))
    rep.add(f"{EPISODES}: split counts", splits == man["splits"], "" if splits == man["splits"] else f"{EPISODES} gives {splits}, manifest {man['splits']}")
    return arrays


def pa_array(x: np.ndarray):
    import pyarrow as pa

    return pa.array(np.asarray(x, np.int64))


def _list_col(table, name: str) -> np.ndarray:
    """A list column with one entry per geometry view, as [rows, views] (columnar)."""
    col = table[name].combine_chunks()
    n = len(col)
    if n == 0:
        return np.zeros((0, 0))
    lens = col.value_lengths().to_numpy(zero_copy_only=False)
    flat = col.flatten().to_numpy(zero_copy_only=False)
    if (lens == lens[0]).all():
        return flat.reshape(n, int(lens[0]))
    vals = col.to_pylist()  # ragged (a damaged table): the slow path, padded
    width = int(lens.max())
    return np.array([v + [0] * (width - len(v)) for v in vals])


def _rows_detail(cols: dict[str, np.ndarray], bad: np.ndarray) -> str:
    idx = np.nonzero(bad)[0]
    if not idx.size:
        return ""
    i = idx[0]
    return f"{idx.size} rows, first: episode {int(cols['episode_index'][i])} frame {int(cols['frame_index'][i])}"


def _check_row_coverage(rep: VerifyReport, eps: dict[str, np.ndarray], cols: dict[str, np.ndarray]) -> None:
    """One row per source frame, in (episode, frame) order, with the right global index;
    vectorised over the rows (no Python object per row)."""
    ep_col, fr_col = cols["episode_index"].astype(np.int64), cols["frame_index"].astype(np.int64)
    code = (ep_col << 32) | fr_col
    lengths = np.maximum(eps["length"], 0)
    starts = np.repeat(np.cumsum(lengths) - lengths, lengths)
    expected = (np.repeat(eps["episode_index"], lengths) << 32) | (np.arange(int(lengths.sum()), dtype=np.int64) - starts)
    expected.sort()
    detail = []
    if not np.array_equal(code, expected):
        uniq, counts = np.unique(code, return_counts=True)
        missing = np.setdiff1d(expected, uniq)
        extra = np.setdiff1d(uniq, expected)
        dups = uniq[counts > 1]
        split = lambda c: (int(c >> 32), int(c & 0xFFFFFFFF))  # noqa: E731
        if missing.size:
            detail.append(f"{missing.size} source frames have no row (first: episode {split(missing[0])[0]} frame {split(missing[0])[1]})")
        if dups.size:
            detail.append(f"{dups.size} rows are duplicated (first: episode {split(dups[0])[0]} frame {split(dups[0])[1]})")
        if extra.size:
            detail.append(f"{extra.size} rows are not source frames (first: episode {split(extra[0])[0]} frame {split(extra[0])[1]})")
    rep.add("exactly one row per source frame", not detail, "; ".join(detail))
    gfrom = _per_row(eps["episode_index"], eps["global_from"], ep_col)
    gidx = np.where(gfrom >= 0, gfrom + fr_col, -1)
    bad = gidx != cols["index"]
    rep.add("global index = episode start + frame", not bad.any(), _rows_detail(cols, bad))
    rep.add("rows ordered by (episode, frame)", bool(np.all(np.diff(code) >= 0)), "")


def _check_fingerprints(rep: VerifyReport, man: dict[str, Any], config_path: Path) -> None:
    from ..config import load_run_config
    from ..engine import build_plan

    cfg = load_run_config(config_path)
    resolved = cfg.resolved()
    rep.add("config matches the release's", sha256_json(resolved) == man["config_sha256"], "" if sha256_json(resolved) == man["config_sha256"] else "the config differs from the one recorded in the manifest")
    plan = build_plan(cfg)
    mismatched, unknown = [], []
    for stage, fps in man["stage_fingerprints"].items():
        units = plan.units.get(stage, [])
        if any(u.pending for u in units):  # keyed on upstream outputs this config's output root does not hold
            unknown.append(stage)
            continue
        if plan.spec(stage).unit == "episode":
            now = {"episodes_column": fingerprint_column(stage), "digest": episode_fingerprints_digest(sorted((u.episode, u.fingerprint) for u in units if u.fingerprint))}  # as the release records them: an episode excluded upstream has no unit
        else:
            now = units[0].fingerprint if units else None
        if now != fps:
            mismatched.append(stage)
    rel = plan.units.get("release", [])
    if rel and rel[0].pending:
        unknown.append("release")
    elif rel and rel[0].fingerprint != man["release_fingerprint"]:
        mismatched.append("release")
    detail = [f"differ for: {', '.join(mismatched)}"] if mismatched else []
    if unknown:  # a later stage's fingerprint is keyed on its upstream's output, which must be in the cache
        detail.append(f"cannot be checked for: {', '.join(unknown)} (their upstream outputs are not in {cfg.path(cfg.output_root)}; "
                      "run `focal-prep run` with this config, or verify with the config whose output root built the release)")
    rep.add("stage fingerprints match the config and dataset", not detail, "; ".join(detail))
