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
    # ------------------------------------------------------------ episodes.parquet, then rows.parquet row group by row group
    # Memory is bounded by one row group of rows.parquet (plus a few integers per episode), whatever the row count.
    if not files_ok and not ((root / ROWS).exists() and (root / EPISODES).exists()):
        return rep
    eps = _check_episodes(rep, root, man)  # runs even when a hash failed, to name the episode
    if eps is None:
        return rep
    try:
        pf = pq.ParquetFile(root / ROWS)
        missing = [c for c in ROW_COLUMNS if c not in pf.schema_arrow.names]
        if missing:
            raise ValueError(f"columns {missing} are missing")
    except Exception as e:  # a damaged or foreign table
        rep.add(f"{ROWS} readable", False, f"{type(e).__name__}: {e}")
        return rep
    n = pf.metadata.num_rows
    if not files_ok:  # only the agreement of the two tables, to name the tampered episode
        tally = _scan_rows(pf, eps, man, None)
        if tally is not None:
            rep.add(f"{EPISODES}: agrees with {ROWS}", not tally.problems, "; ".join(tally.problems[:5]))
        return rep
    rep.add("row count", n == man["rows"]["count"] == man["counts"]["rows"], f"table {n}, manifest {man['rows']['count']}/{man['counts']['rows']}")

    # ------------------------------------------------------------ shards
    targets: dict[tuple[str, str], list[tuple[int, int, Path]]] = {}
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
    complete = len(targets) == len(BRANCH_DIMS) * len(SCOPES)

    # ------------------------------------------------------------ rows: keys, agreement with episodes.parquet, values
    tally = _scan_rows(pf, eps, man, targets if complete else None)
    if tally is None:
        rep.add(f"{ROWS} readable", False, "a row group cannot be read")
        return rep
    rep.add(f"{EPISODES}: agrees with {ROWS}", not tally.problems, "; ".join(tally.problems[:5]))
    rep.add("exactly one row per source frame", not tally.coverage_detail(), "; ".join(tally.coverage_detail()))
    rep.add("global index = episode start + frame", not tally.bad_index.count, tally.bad_index.detail())
    rep.add("rows ordered by (episode, frame)", not tally.unordered.count, "")
    if not complete:
        return rep
    rep.add("clip schedule", not tally.clip.count, f"{tally.clip.count} rows disagree with t + round(k*H/K) < length")
    for b in BRANCH_DIMS:
        for s in SCOPES:
            rep.add(f"{b}/{s}: finite", not tally.nonfinite[(b, s)].count, tally.nonfinite[(b, s)].detail())
            rep.add(f"{b}/{s}: invalid rows are exact zeros", not tally.nonzero[(b, s)].count, tally.nonzero[(b, s)].detail())
            rule = tally.rule[(b, s)]
            if b == "geometry":
                rep.add(f"geometry/{s}: validity = some view has mask mass", not rule.count, rule.detail())
            else:
                rep.add(f"motion/{s}: validity = mask mass and complete clip", not rule.count, rule.detail())
            count = tally.valid[(b, s)]
            rep.add(f"{b}/{s}: valid count", count == man["counts"][b][s], f"rows say {count}, manifest {man['counts'][b][s]}")
    moments = tally.moments
    train_eps = eps["episode_index"][eps["train"]]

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


class _Shards:
    """Rows [r0, r1) of one branch and scope across its shard files, CHUNK_ROWS at a time, by
    plain reads (a memory map would keep every page it touched resident: the whole shard)."""

    def __init__(self, parts: list[tuple[int, int, Path]], dim: int) -> None:
        self.parts, self.dim = parts, dim
        self._open: tuple[int, Any, int] | None = None  # (part, file, data offset)

    def _file(self, k: int):
        if self._open is None or self._open[0] != k:
            if self._open is not None:
                self._open[1].close()
            f = open(self.parts[k][2], "rb")
            version = np.lib.format.read_magic(f)
            (np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0)(f)
            self._open = (k, f, f.tell())
        return self._open[1], self._open[2]

    def chunks(self, r0: int, r1: int):
        k = 0
        while r0 < r1:
            while self.parts[k][1] <= r0:
                k += 1
            start, stop, _ = self.parts[k]
            f, data = self._file(k)
            take = min(r1, stop, r0 + CHUNK_ROWS) - r0
            f.seek(data + (r0 - start) * self.dim * 4)
            yield r0, np.fromfile(f, dtype="<f4", count=take * self.dim).reshape(take, self.dim)
            r0 += take

    def close(self) -> None:
        if self._open is not None:
            self._open[1].close()
            self._open = None


class _Rows:
    """A count of rows that break a rule, and the first one's (episode, frame)."""

    def __init__(self) -> None:
        self.count, self.first = 0, None

    def add(self, bad: np.ndarray, ep: np.ndarray, fr: np.ndarray) -> None:
        c = int(np.count_nonzero(bad))
        if c:
            if self.first is None:
                j = int(np.argmax(bad))
                self.first = (int(ep[j]), int(fr[j]))
            self.count += c

    def detail(self) -> str:
        return f"{self.count} rows, first: episode {self.first[0]} frame {self.first[1]}" if self.count else ""


class _Tally:
    """What the row pass found, accumulated row group by row group."""

    def __init__(self, n_episodes: int) -> None:
        self.problems: list[str] = []
        self.rows_per_episode = np.zeros(n_episodes, np.int64)
        self.first_gap = np.full(n_episodes, -1, np.int64)  # first frame without a row, where a later one has a row
        self.dups, self.extra, self.unordered, self.bad_index, self.clip = _Rows(), _Rows(), _Rows(), _Rows(), _Rows()
        keys = [(b, s) for b in BRANCH_DIMS for s in SCOPES]
        self.nonfinite = {k: _Rows() for k in keys}
        self.nonzero = {k: _Rows() for k in keys}
        self.rule = {k: _Rows() for k in keys}
        self.valid = {k: 0 for k in keys}
        self.moments = {k: Moments.empty(BRANCH_DIMS[k[0]]) for k in keys}
        self.lengths = np.zeros(0, np.int64)
        self.episodes = np.zeros(0, np.int64)

    def coverage_detail(self) -> list[str]:
        out = []
        short = np.nonzero(self.rows_per_episode < self.lengths)[0]
        gaps = np.nonzero(self.first_gap >= 0)[0]
        missing = int(np.maximum(self.lengths - self.rows_per_episode, 0).sum())
        if missing:
            k = int(min(short.min() if short.size else 1 << 62, gaps.min() if gaps.size else 1 << 62))
            f = int(self.first_gap[k]) if self.first_gap[k] >= 0 else int(self.rows_per_episode[k])
            out.append(f"{missing} source frames have no row (first: episode {int(self.episodes[k])} frame {f})")
        if self.dups.count:
            out.append(f"{self.dups.count} rows are duplicated (first: episode {self.dups.first[0]} frame {self.dups.first[1]})")
        if self.extra.count:
            out.append(f"{self.extra.count} rows are not source frames (first: episode {self.extra.first[0]} frame {self.extra.first[1]})")
        return out


def _scan_rows(pf, eps: dict[str, Any], man: dict[str, Any], targets: dict | None) -> _Tally | None:
    """One pass over rows.parquet, row group by row group: keys (one row per source frame, in
    order, the right global index), agreement with episodes.parquet (split, task, exclusion,
    first global index, length) and, with ``targets``, every value check and the statistics'
    moments over the shards' rows of the group."""
    import pyarrow.compute as pc

    t_ep, t_len, t_from = eps["episode_index"], eps["length"], eps["global_from"]
    tally = _Tally(len(t_ep))
    tally.lengths, tally.episodes = np.maximum(t_len, 0), t_ep
    H, K = man["targets"]["motion"]["horizon"], man["targets"]["motion"]["clip_frames"]
    last = max(clip_frames(0, H, K))
    readers = {k: _Shards(v, BRANCH_DIMS[k[0]]) for k, v in targets.items()} if targets else {}
    prev_code = -1
    first_seen = np.zeros(len(t_ep), bool)
    reported: set[tuple[str, int]] = set()
    r0 = 0
    t_prev_ep, t_prev_fr = None, None
    try:
        for g in range(pf.num_row_groups):
            try:
                t = pf.read_row_group(g, columns=ROW_COLUMNS)
            except Exception:
                return None
            m = t.num_rows
            ep = t["episode_index"].to_numpy().astype(np.int64)
            fr = t["frame_index"].to_numpy().astype(np.int64)
            idx = t["index"].to_numpy().astype(np.int64)
            excluded = t["excluded"].to_numpy(zero_copy_only=False).astype(bool)
            # keys: strictly increasing (episode, frame); each row a frame of a known episode
            code = (ep << 32) | (fr & 0xFFFFFFFF)
            d = np.diff(np.concatenate([[prev_code], code]))
            tally.dups.add(d == 0, ep, fr)
            tally.unordered.add(d < 0, ep, fr)
            prev_code = int(code[-1]) if m else prev_code
            k = np.clip(np.searchsorted(t_ep, ep), 0, max(len(t_ep) - 1, 0))
            known = (t_ep[k] == ep) if len(t_ep) else np.zeros(m, bool)
            row_len = np.where(known, t_len[k] if len(t_ep) else 0, -1)
            frame_ok = known & (fr >= 0) & (fr < row_len)
            tally.extra.add(~frame_ok & (d != 0), ep, fr)
            counted = frame_ok & (d > 0)
            np.add.at(tally.rows_per_episode, k[counted], 1)
            # a frame skipped inside an episode: this row's frame is beyond the previous one + 1
            prev_fr = np.concatenate([[-1], fr[:-1]]) if m else fr
            same = np.concatenate([[False], ep[1:] == ep[:-1]]) if m else np.zeros(0, bool)
            if m and t_prev_ep is not None and ep[0] == t_prev_ep:
                same[0], prev_fr[0] = True, t_prev_fr
            expect = np.where(same, prev_fr + 1, 0)
            gap = counted & (fr > expect)
            for j in np.nonzero(gap)[0]:
                if tally.first_gap[k[j]] < 0:
                    tally.first_gap[k[j]] = expect[j]
            t_prev_ep, t_prev_fr = (int(ep[-1]), int(fr[-1])) if m else (None, None)
            gfrom = np.where(known, t_from[k] if len(t_ep) else 0, -1)
            tally.bad_index.add(np.where(gfrom >= 0, gfrom + fr, -1) != idx, ep, fr)
            # agreement with episodes.parquet, at each episode's first row
            new = known & ~first_seen[k]
            for j in np.nonzero(new)[0]:
                e = int(ep[j])
                first_seen[k[j]] = True
                if idx[j] != t_from[k[j]] and fr[j] == 0:
                    tally.problems.append(f"episode {e}: global_from {int(t_from[k[j]])}, its first row in {ROWS} has index {int(idx[j])}")
                if excluded[j] != eps["excluded"][k[j]]:
                    tally.problems.append(f"episode {e}: excluded is {'set' if eps['excluded'][k[j]] else 'empty'}, {ROWS} says {'excluded' if excluded[j] else 'not excluded'}")
            for c in ("split", "task"):
                mine = eps[c].take(pa_array(k[known]))
                theirs = t[c].filter(pa_array_bool(known))
                diff = pc.invert(pc.fill_null(pc.equal(mine, theirs), False)).to_numpy(zero_copy_only=False)
                for j in np.nonzero(diff)[0][:1]:
                    e = int(ep[known][j])
                    if (c, e) not in reported:
                        reported.add((c, e))
                        tally.problems.append(f"episode {e}: {c} {mine[int(j)].as_py()!r}, {ROWS} says {theirs[int(j)].as_py()!r}")
            if readers:
                in_train = known & (eps["train"][k] if len(t_ep) else np.zeros(m, bool))
                _check_values(tally, t, readers, r0, ep, fr, row_len, excluded, in_train, last)
            r0 += m
    finally:
        for rd in readers.values():
            rd.close()
    for j in np.nonzero(tally.rows_per_episode != tally.lengths)[0][:5]:
        tally.problems.append(f"episode {int(t_ep[j])}: length {int(t_len[j])}, {ROWS} has {int(tally.rows_per_episode[j])} rows")
    return tally


def _check_values(tally: _Tally, t, readers: dict, r0: int, ep: np.ndarray, fr: np.ndarray, row_len: np.ndarray, excluded: np.ndarray,
                  in_train: np.ndarray, last: int) -> None:
    """The value checks of one row group (rows r0 .. r0 + len(t) of the release)."""
    m = t.num_rows
    expect_complete = (fr >= 0) & (fr + last < row_len) & ~excluded  # an excluded episode has no clips
    tally.clip.add(t["motion_clip_complete"].to_numpy(zero_copy_only=False).astype(bool) != expect_complete, ep, fr)
    for (b, s), rd in readers.items():
        valid = t[f"{b}_valid_{s}"].to_numpy(zero_copy_only=False).astype(bool)
        finite, nz = np.ones(m, bool), np.zeros(m, bool)
        mom = tally.moments[(b, s)]
        for a, chunk in rd.chunks(r0, r0 + m):
            lo, hi = a - r0, a - r0 + len(chunk)
            finite[lo:hi] = np.isfinite(chunk).all(axis=1)
            nz[lo:hi] = np.any(chunk != 0, axis=1)
            sel = in_train[lo:hi] & valid[lo:hi]
            if sel.any():
                mom = mom.merge(Moments.of(chunk[sel]))
        tally.moments[(b, s)] = mom
        tally.nonfinite[(b, s)].add(~finite, ep, fr)
        tally.nonzero[(b, s)].add(nz & ~valid, ep, fr)
        if b == "geometry":
            vm, vv = _list_col(t, f"geometry_view_mass_{s}"), _list_col(t, f"geometry_view_valid_{s}")
            rule = (vm > 0).any(axis=1) & ~excluded if vm.size else np.zeros(m, bool)
            bad = (valid != rule) | (np.any(vv != (vm > 0), axis=1) if vm.size else np.zeros(m, bool))
        else:
            rule = (t[f"motion_mass_{s}"].to_numpy(zero_copy_only=False) > 0) & expect_complete & ~excluded
            bad = valid != rule
        tally.rule[(b, s)].add(bad, ep, fr)
        tally.valid[(b, s)] += int(valid.sum())


def _check_episodes(rep: VerifyReport, root: Path, man: dict[str, Any]) -> dict[str, Any] | None:
    """episodes.parquet, one row group at a time: its schema and order, the per-episode stage
    fingerprints against the manifest's digests, exclusions and split counts against the
    manifest. Returns what the row pass needs: 3 integers and 2 flags per episode as NumPy,
    split and task as Arrow."""
    import pyarrow as pa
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
    out: dict[str, list] = {k: [] for k in ("episode_index", "length", "global_from", "excluded", "train", "split", "task")}
    problems: list[str] = []
    splits: dict[str, dict[str, int]] = {}
    excluded_found: dict[str, str] = {}
    prev = -1
    for g in range(pf.num_row_groups):
        t = pf.read_row_group(g, columns=need)
        idx = t["episode_index"].to_numpy().astype(np.int64)
        length = t["length"].to_numpy().astype(np.int64)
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
        out["episode_index"].append(idx)
        out["length"].append(length)
        out["global_from"].append(t["global_from"].to_numpy().astype(np.int64))
        out["excluded"].append(exc)
        out["train"].append(pc.equal(t["split"], "train").to_numpy(zero_copy_only=False) & ~exc)
        out["split"].append(t["split"].combine_chunks())
        out["task"].append(t["task"].combine_chunks())
    arrays: dict[str, Any] = {k: np.concatenate(v) if v else np.zeros(0, bool if k in ("excluded", "train") else np.int64)
                              for k, v in out.items() if k not in ("split", "task")}
    for k in ("split", "task"):
        arrays[k] = pa.concat_arrays(out[k]) if out[k] else pa.array([], pa.string())
    rep.add(f"{EPISODES}: episode count", len(arrays["episode_index"]) == man["episodes"]["count"],
            f"{len(arrays['episode_index'])} episodes, manifest says {man['episodes']['count']}")
    if problems:
        rep.add(f"{EPISODES}: episodes in order", False, "; ".join(problems[:5]))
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


def pa_array_bool(x: np.ndarray):
    import pyarrow as pa

    return pa.array(np.asarray(x, bool))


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
