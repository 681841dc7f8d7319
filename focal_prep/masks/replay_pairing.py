"""Which raw episode each dataset episode replays, decided once per run for the whole dataset.

- ``episode_map: index``: dataset episode i replays the i-th raw episode (``robocasa-extras``:
  the one named by its index). When the raw file keeps actions and the dataset has the
  ``actions_key`` column, every pairing is checked against them: an episode whose actions are
  another raw demo's is refused, naming that demo (robosuite's own data collection numbers
  demos in ``os.listdir`` order of timestamped folders, not in recording order); one whose
  actions match no raw demo while others' do is refused too. Where actions cannot be compared
  the image alignment check is the only guard (docs/replay.md).
- ``episode_map: actions``: each dataset episode's actions are looked up among the raw
  episodes' (``replay_match.ActionIndex``).

Both the raw actions and the dataset's action column are read once per process and cached by
the files' (path, size, mtime): planning and every unit of a worker reuse them, so a run is
linear in its episodes (it was quadratic: every unit re-read and re-hashed every raw episode).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError
from .replay_match import ActionIndex, EpisodeMatch
from .replay_readers import RawEpisodeReader


@dataclass
class Pairing:
    episode: int
    raw: str | None  # the raw episode to replay; None when refused
    how: str  # index mode: "index"; actions mode: "exact", "nearest", "unmatched", "ambiguous"
    actions: str  # "verified", "mispaired", "unmatched", or "not compared: <why>"
    looks_like: str | None = None  # the raw episode whose actions the dataset episode has (when mispaired)
    match: EpisodeMatch | None = None
    error: str | None = None  # why the episode is refused

    def as_dict(self) -> dict[str, Any]:
        return {"raw": self.raw, "how": self.how, "actions": self.actions, "looks_like": self.looks_like,
                "match": self.match.as_dict() if self.match else None, "error": self.error}


_RAW: dict[tuple, ActionIndex | None] = {}
_DATASET: dict[tuple, tuple[tuple, dict[int, np.ndarray], dict[str, tuple], tuple]] = {}
_BUILDS: list[tuple] = []
_PAIRINGS: dict[tuple, dict[int, Pairing]] = {}


def raw_action_index(reader: RawEpisodeReader) -> ActionIndex | None:
    """Every raw episode's actions, hashed once per process; None when any raw episode keeps
    none (RoboCasa's extras; a recording without actions)."""
    stats = reader.stats() if hasattr(reader, "stats") else None
    key = (type(reader).__name__, str(reader.path), stats)
    if stats is None or key not in _RAW:
        acts = {k: reader.actions(k) for k in reader.keys()}
        index = None if any(a is None for a in acts.values()) else ActionIndex(acts)  # type: ignore[arg-type]
        if stats is None:
            return index
        if len(_RAW) >= 4:
            _RAW.pop(next(iter(_RAW)))
        _RAW[key] = index
    return _RAW[key]


def _dataset_version(source: Any) -> tuple:
    """What tells a cached action column is stale without touching every data file: the
    metadata and every folder under ``data/`` (adding or replacing a file changes its folder)."""
    root = Path(source.root)
    meta = [root / "meta" / "info.json", root / "meta" / "episodes.jsonl"]
    dirs = [root / "data", *sorted(p for p in (root / "data").iterdir() if p.is_dir())] if (root / "data").is_dir() else []
    return tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in meta + dirs if p.exists())


def _dataset_actions(source: Any, actions_key: str, own_file: str | None = None) -> tuple[tuple, dict[int, np.ndarray]] | None:
    """(version, actions per episode) of the dataset, cached per process. ``own_file``: the
    data file of the episode asking, checked too (a file rewritten in place)."""
    if actions_key not in getattr(source, "features", {}):
        return None
    key = (str(Path(source.root).resolve()), actions_key)
    version = _dataset_version(source)
    hit = _DATASET.get(key)
    if hit is not None and own_file is not None and hit[0] == version:
        p = Path(own_file)
        if hit[2].get(str(p)) != (p.stat().st_size, p.stat().st_mtime_ns):
            hit = None
    if hit is None or hit[0] != version:
        files = source.data_files()
        stats = {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in files}
        acts = {ep: np.asarray(a, np.float32) for ep, a in source.column_by_episode(actions_key).items()}
        if len(_DATASET) >= 4 and key not in _DATASET:
            _DATASET.pop(next(iter(_DATASET)))
        _BUILDS.append(key)
        _DATASET[key] = hit = (version, acts, stats, (key, len(_BUILDS)))  # the last: this snapshot's identity
    return hit[3], hit[1]


def dataset_actions(source: Any, actions_key: str) -> dict[int, np.ndarray] | None:
    """The dataset's action column per episode (float32), read once per process and dataset
    version; None when the dataset has no such column."""
    hit = _dataset_actions(source, actions_key)
    return None if hit is None else hit[1]


def dataset_pairings(params: Any, reader: RawEpisodeReader, source: Any, own_file: str | None = None) -> dict[int, Pairing] | None:
    """Every dataset episode's pairing, where the dataset has the action column (matches
    depend on the other episodes: a raw demo claimed twice), computed once per process and
    file versions; None without the column (then each episode pairs on its own)."""
    hit = _dataset_actions(source, params.actions_key, own_file)
    if hit is None:
        return None
    raw_stats = reader.stats() if hasattr(reader, "stats") else tuple(reader.keys())
    key = (params.format, str(reader.path), raw_stats, hit[0], params.episode_map, params.actions_key, params.match_threshold)
    if key not in _PAIRINGS:
        if len(_PAIRINGS) >= 4:
            _PAIRINGS.pop(next(iter(_PAIRINGS)))
        _PAIRINGS[key] = pair_episodes(params, reader, source, sorted(hit[1]))
    return _PAIRINGS[key]


def pairing_of(params: Any, reader: RawEpisodeReader, source: Any, episode: int, whole: dict[int, Pairing] | None = None) -> Pairing:
    """One dataset episode's pairing (``whole``: ``dataset_pairings``, when already at hand)."""
    whole = whole if whole is not None else dataset_pairings(params, reader, source)
    if whole is not None and episode in whole:
        return whole[episode]
    return pair_episodes(params, reader, source, [episode])[episode]


def index_key(fmt: str, keys: list[str], episode: int) -> str | None:
    """The raw episode ``episode_map: index`` pairs a dataset episode with (None: none)."""
    if fmt == "robocasa-extras":  # named by the dataset's episode index
        k = f"episode_{episode:06d}"
        return k if k in set(keys) else None
    return keys[episode] if 0 <= episode < len(keys) else None


def pair_episodes(params: Any, reader: RawEpisodeReader, source: Any, episodes: list[int]) -> dict[int, Pairing]:
    """The pairing of every dataset episode (see the module docstring). Never raises for one
    episode: a refused pairing carries its ``error`` (the unit raises it, so that
    ``on_bad_episode: exclude`` excludes that episode only)."""
    keys = reader.keys()
    index = raw_action_index(reader)
    ds = dataset_actions(source, params.actions_key)
    out: dict[int, Pairing] = {}
    if params.episode_map == "actions":
        if index is None:
            raise DataError("episode_map 'actions' needs actions in every raw episode", file=str(reader.path), field="actions")
        if ds is None:
            raise DataError(f"episode_map 'actions' needs the dataset's action column {params.actions_key!r}; "
                            "name it with stages.masks.actions_key", field="stages.masks.actions_key")
        matches = index.match_all({ep: ds[ep] for ep in episodes if ep in ds}, params.match_threshold)
        for ep in episodes:
            m = matches.get(ep)
            if m is None:
                out[ep] = Pairing(ep, None, "unmatched", "not compared: no rows", error="the episode has no rows in the dataset's data files")
                continue
            err = None if m.raw else (f"no raw episode matches by actions ({m.how}, mean |action difference| {m.distance:.3g}"
                                      + (f", candidates {m.candidates}" if m.candidates else "") + f"; match_threshold {params.match_threshold})")
            out[ep] = Pairing(ep, m.raw, m.how, "verified" if m.raw else m.how, match=m, error=err)
        return out
    why_not = ("the raw layout keeps no actions" if index is None else
               f"the dataset has no {params.actions_key!r} column (stages.masks.actions_key)" if ds is None else None)
    checked: dict[int, EpisodeMatch] = {}
    if why_not is None:
        checked = index.match_all({ep: ds[ep] for ep in episodes if ep in ds}, params.match_threshold)  # type: ignore[union-attr]
    comparable = any(m.raw is not None or m.candidates for m in checked.values())
    for ep in episodes:
        key = index_key(params.format, keys, ep)
        if key is None:
            have = f"the raw data has {len(keys)} episodes" + (f" ({keys[0]}..{keys[-1]})" if keys else "")
            out[ep] = Pairing(ep, None, "index", "no raw episode", error=f"no raw episode for dataset episode {ep}: {have}")
            continue
        m = checked.get(ep)
        if why_not is not None or m is None:
            out[ep] = Pairing(ep, key, "index", f"not compared: {why_not or 'no rows'}")
        elif m.raw == key or key in m.candidates:
            out[ep] = Pairing(ep, key, "index", "verified", match=m)
        elif m.raw is not None or m.candidates:
            like = m.raw or " or ".join(m.candidates)
            out[ep] = Pairing(ep, None, "index", "mispaired", looks_like=like, match=m, error=(
                f"episode_map 'index' pairs it with raw {key}, but its actions are those of raw {like} ({m.how} match): "
                "the raw episodes are not numbered in the dataset's order (robosuite's data collection numbers them in "
                "directory-listing order); set stages.masks.episode_map: actions"))
        elif comparable:
            out[ep] = Pairing(ep, None, "index", "unmatched", match=m, error=(
                f"episode_map 'index' pairs it with raw {key}, but its actions match no raw episode (nearest mean |action "
                f"difference| {m.distance:.3g}) while other episodes' do: its raw episode is missing or the order differs"))
        else:
            out[ep] = Pairing(ep, key, "index", "not compared: the dataset's actions match no raw episode's (another action space?)")
    return out
