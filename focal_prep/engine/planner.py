"""The plan: for every (stage, unit) its fingerprint, whether it is cached, and why not.

fingerprint = sha256(stage name, stage version, the hash of the code it runs (the stage's
and its configured backend's, nothing else), the versions of the libraries they declare, its
resolved parameters, the *content* of the upstream outputs it reads (the SHA-256 of each file,
recorded when that upstream unit was committed), the episode's content fingerprint and its
per-episode inputs). So a changed parameter changes that stage's fingerprints; a downstream
stage re-runs only if the upstream bytes it reads change; an episode's edit changes that
episode's units only.

A unit whose upstream has yet to run has no fingerprint at plan time: it is planned to run
("pending"), and the runner decides when its upstream is done: if the upstream output it
reads came out byte-identical, its earlier result is found again and nothing runs.

Planning is linear in the number of episodes: the stage-wide part is hashed once, units are
indexed by episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import RunConfig
from ..errors import ConfigError, DataError
from ..hashing import sha256_json
from ..sources import EpisodeInfo
from .codehash import code_digest, library_versions
from .stage import Stage, StageSpec, load_stage_specs
from .store import RECORD, UnitStore, unit_key


@dataclass
class PlannedUnit:
    stage: str
    unit: str
    episode: int | None
    fingerprint: str  # "" while pending
    inputs: dict[str, Any]
    status: str  # "cached" | "run" | "excluded" | "blocked" | "skipped"
    reason: str = ""
    pending: bool = False  # its fingerprint waits for the upstream outputs it reads
    forced: bool = False  # run even if its record exists (--force, or its external output is missing)
    digests: dict[str, Any] | None = None  # a cached unit's output digests (from its record)


def record_digests(rec: dict[str, Any]) -> dict[str, Any]:
    """What downstream fingerprints read of a committed record: each output file's SHA-256,
    the exclusion, and the digests of its parameters and summary. Records from before
    output digests were kept give their fingerprint instead (downstream re-runs once)."""
    files = rec.get("digests")
    if not isinstance(files, dict):
        return {"legacy_fingerprint": rec.get("fingerprint")}
    return {"files": files, "excluded": rec.get("excluded"), "params": sha256_json((rec.get("inputs") or {}).get("params")),
            "summary": sha256_json(rec.get("summary")), "fingerprint": rec.get("fingerprint")}


def upstream_digest(digests: dict[str, Any], reads: tuple[str, ...] | None) -> str:
    """The digest of what a downstream stage reads of one upstream unit: the named files (and
    the exclusion), or everything (``reads`` None: every file, the record's parameters, summary
    and fingerprint, e.g. for a release that records them)."""
    if "legacy_fingerprint" in digests:
        return sha256_json(digests)
    if reads is None:
        return sha256_json(digests)
    return sha256_json({"files": {f: digests["files"].get(f) for f in reads}, "excluded": digests.get("excluded")})


@dataclass
class Plan:
    config: RunConfig
    specs: list[StageSpec]
    selected: list[str]
    episodes: list[EpisodeInfo]
    units: dict[str, list[PlannedUnit]] = field(default_factory=dict)
    store: UnitStore | None = None
    by_episode: dict[str, dict[int, PlannedUnit]] = field(default_factory=dict)
    present: dict[str, set[str]] = field(default_factory=dict)  # stage -> units with a cache folder
    stages: dict[str, Stage] = field(default_factory=dict)  # the stage objects (resolving pending units)
    base: dict[str, tuple[dict[str, Any], str]] = field(default_factory=dict)  # stage -> (stage-wide inputs, their digest)

    def spec(self, name: str) -> StageSpec:
        return next(s for s in self.specs if s.name == name)

    def unit(self, stage: str, episode: int) -> PlannedUnit:
        return self.by_episode[stage][episode]

    @property
    def episode_info(self) -> dict[int, EpisodeInfo]:
        return {e.episode_index: e for e in self.episodes}

    def counts(self, stage: str) -> dict[str, int]:
        out: dict[str, int] = {}
        for u in self.units.get(stage, []):
            out[u.status] = out.get(u.status, 0) + 1
        return out

    def describe(self) -> str:
        lines = [f"plan for {self.config.source_path} ({len(self.episodes)} episodes)"]
        for name in self.selected:
            c = self.counts(name)
            summary = ", ".join(f"{v} {k}" for k, v in sorted(c.items())) or "no units"
            lines.append(f"  {name}: {summary}")
            for u in self.units.get(name, []):
                if u.status != "cached":
                    fp = "pending" if u.pending else u.fingerprint[:12]
                    lines.append(f"    {u.unit} [{fp}] {u.status}: {u.reason}")
        return "\n".join(lines)

    # -- fingerprints (the planner's, and the runner's for pending units)

    def upstream_units(self, name: str, ep: int | None) -> dict[str, Any]:
        """stage -> the upstream unit (episode unit) or {episode: unit} (a dataset unit reads
        every episode's unit of an episode stage)."""
        spec = self.spec(name)
        out: dict[str, Any] = {}
        for n in spec.needs:
            if self.spec(n).unit == "dataset":
                out[n] = self.units[n][0]
            elif ep is not None:
                out[n] = self.by_episode[n][ep]
            else:
                out[n] = {u.episode: u for u in self.units[n]}
        return out

    def unit_inputs(self, name: str, ep: EpisodeInfo | None, digests: dict[str, Any]) -> tuple[dict[str, Any], str]:
        """(inputs, fingerprint) of a unit from the digests of the upstream outputs it reads
        (``digests``: stage -> digest, or {episode: digest} for a dataset unit)."""
        base, base_digest = self.base[name]
        extra = self.stages[name].unit_inputs(self.config, ep) if ep is not None else None
        inputs = {**base, "upstream": digests, "episode": ep.fingerprint if ep is not None else None, "extra": extra}
        fp = sha256_json({"base": base_digest, "upstream": digests, "episode": inputs["episode"], "extra": extra})
        return inputs, fp

    def digests_for(self, name: str, upstream: dict[str, Any], digest_of: Any) -> dict[str, Any] | None:
        """stage -> digest of what ``name`` reads of each upstream unit, or None when one of
        them has no output yet. ``digest_of(unit)`` gives a settled unit's output digests."""
        reads = type(self.stages[name]).reads
        out: dict[str, Any] = {}
        for n, u in upstream.items():
            r = reads.get(n)
            if isinstance(u, dict):
                per: dict[str, str] = {}
                for e, uu in u.items():
                    d = digest_of(uu)
                    if d is None:
                        if uu.status == "excluded" and not uu.pending:  # excluded upstream: no output, a reason
                            per[str(e)] = sha256_json({"excluded": uu.reason})
                            continue
                        return None
                    per[str(e)] = upstream_digest(d, r)
                out[n] = per
            else:
                d = digest_of(u)
                if d is None:
                    return None
                out[n] = upstream_digest(d, r)
        return out


def _diff(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {_short(a)} -> {_short(b)}")
    return out


def _short(v: Any) -> str:
    s = str(v)
    return s if len(s) <= 40 else s[:37] + "..."


def why(old: dict[str, Any] | None, inputs: dict[str, Any]) -> str:
    if old is None:
        return "no earlier result"
    prev = old.get("inputs", {})
    if prev.get("code_version") != inputs["code_version"]:
        return f"stage code version changed {prev.get('code_version')} -> {inputs['code_version']}"
    if prev.get("code") != inputs.get("code"):
        return "the stage's code changed (focal_prep source)"
    if prev.get("libraries") != inputs.get("libraries"):
        old_l, new_l = prev.get("libraries") or {}, inputs.get("libraries") or {}
        return "library versions changed: " + ", ".join(f"{k} {old_l.get(k)} -> {new_l.get(k)}" for k in sorted(set(old_l) | set(new_l)) if old_l.get(k) != new_l.get(k))
    if prev.get("episode") != inputs["episode"]:
        return "episode content changed"
    if prev.get("extra") != inputs.get("extra"):
        return "per-episode input changed: " + ", ".join(k for k in (inputs.get("extra") or {}) if (prev.get("extra") or {}).get(k) != inputs["extra"][k])
    changes = _diff(prev.get("params", {}), inputs["params"])
    if changes:
        return "parameter changed: " + "; ".join(changes[:3])
    ups = [k for k in inputs["upstream"] if (prev.get("upstream") or {}).get(k) != inputs["upstream"][k]]
    if ups:
        return f"upstream output changed: {', '.join(ups)}"
    return "inputs changed"


_why = why  # the old name


def select_stages(specs: list[StageSpec], stage: str | None, until: str | None) -> tuple[list[str], set[str]]:
    """Stages to plan, and the ones the user asked for. ``--stage X`` plans X and its upstream
    (upstream units already cached are not recomputed); ``--until X`` runs every stage up to
    and including X in DAG order."""
    names = [s.name for s in specs]
    by = {s.name: s for s in specs}
    for n in (stage, until):
        if n is not None and n not in by:
            raise KeyError(f"unknown stage {n!r}; stages: {', '.join(names)}")
    if stage is not None:
        need: set[str] = set()

        def up(n: str) -> None:
            if n not in need:
                need.add(n)
                for m in by[n].needs:
                    up(m)

        up(stage)
        return [n for n in names if n in need], {stage}
    if until is not None:
        sel = names[: names.index(until) + 1]
        return sel, set(sel)
    return names, set(names)


def build_plan(
    config: RunConfig,
    *,
    stage: str | None = None,
    until: str | None = None,
    episodes: list[int] | None = None,
    force: bool = False,
    all_episodes: list[EpisodeInfo] | None = None,
) -> Plan:
    from ..sources import source_for

    if stage is not None and until is not None:
        raise ConfigError(f"--stage {stage} and --until {until} cannot be combined: --stage runs one stage (and what it needs), --until every stage up to one")
    if episodes is not None and not episodes:
        raise ConfigError("--episodes selects no episode")
    specs = load_stage_specs()
    selected, requested = select_stages(specs, stage, until)
    out_root = config.path(config.output_root)
    try:
        (out_root / "cache").mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError, PermissionError, OSError) as e:
        raise ConfigError(f"{config.source_path}: output_root {out_root} cannot be a folder here: {e.strerror or e}") from None
    if all_episodes is None:
        all_episodes = source_for(config).episodes()
    if "release" in selected and config.stages.release is None:
        raise ConfigError(f"{config.source_path}: stages.release: no release configured (give it a name and a version, "
                          "e.g. `release: {name: my-dataset, version: '1'}`), or run `--until stats`")
    check_named_episodes(config, all_episodes)
    chosen = all_episodes
    if episodes is not None:
        known = {e.episode_index for e in all_episodes}
        unknown = sorted(set(episodes) - known)
        if unknown:
            raise KeyError(f"episodes {unknown} are not in the dataset (it has {len(known)} episodes)")
        wanted = set(episodes)
        chosen = [e for e in all_episodes if e.episode_index in wanted]
    store = UnitStore(out_root)
    plan = Plan(config=config, specs=specs, selected=selected, episodes=chosen, store=store)
    plan.stages = {s.name: s.load_class()() for s in specs if s.name in selected}
    # each stage's units ask for the resources of the backend it is configured with
    plan.specs = [s.model_copy(update={"resources": plan.stages[s.name].resources(config, s)}) if s.name in plan.stages else s for s in specs]

    excluded: dict[int, str] = {}  # episode -> the earliest stage's reason (an excluded episode drops its later units)
    for name in selected:
        spec = plan.spec(name)
        st = plan.stages[name]
        st.check(config, all_episodes)
        params = st.params(config)
        base = {"stage": name, "code_version": st.version, "code": code_digest(tuple(st.code_modules(config))),
                "libraries": library_versions(tuple(st.libraries(config, spec))), "params": params}
        plan.base[name] = (base, sha256_json(base))  # the stage-wide part, hashed once
        plan.present[name] = store.present_units(name)
        forced = force and name in requested
        units: list[PlannedUnit] = []
        if spec.unit == "episode":
            for ep in chosen:
                if ep.episode_index in excluded:
                    units.append(PlannedUnit(name, unit_key(ep.episode_index), ep.episode_index, "", {}, "excluded", f"excluded upstream: {excluded[ep.episode_index]}"))
                else:
                    units.append(_plan_unit(plan, name, ep, forced))
        else:
            if episodes is not None:
                units.append(PlannedUnit(name, "dataset", None, "", {}, "skipped", "--episodes selects a subset; dataset-level stages need all episodes"))
            else:
                u = _plan_unit(plan, name, None, forced)
                if u.status == "cached" and (reason := st.external_output_missing(config, u.fingerprint)):
                    u.status, u.reason, u.forced = "run", reason, True
                units.append(u)
        plan.units[name] = units
        plan.by_episode[name] = {u.episode: u for u in units if u.episode is not None}
        for u in units:
            if u.status == "excluded" and u.episode is not None:
                excluded.setdefault(u.episode, u.reason)
    return plan


def check_named_episodes(config: RunConfig, episodes: list[EpisodeInfo]) -> None:
    """Everything the config names by episode or frame must exist, before any unit runs."""
    lengths = {e.episode_index: e.length for e in episodes}
    where = config.source_path or "run config"
    for name, eps in config.split.assign.items():
        missing = sorted(set(eps) - set(lengths))
        if missing:
            raise ConfigError(f"{where}: split.assign.{name} names episodes {missing[:10]} that the dataset does not have (it has {len(lengths)})")
    for branch in ("geometry", "motion"):
        for e, f in getattr(config.stages, branch).audit.rows:
            if e not in lengths:
                raise ConfigError(f"{where}: stages.{branch}.audit.rows names episode {e}, which the dataset does not have")
            if not 0 <= f < lengths[e]:
                raise ConfigError(f"{where}: stages.{branch}.audit.rows names frame {f} of episode {e}, which has frames 0..{lengths[e] - 1}")


def planned_digests(u: PlannedUnit) -> dict[str, Any] | None:
    """A settled-at-plan-time unit's output digests (cached, or excluded with a record)."""
    return u.digests if u.status in ("cached", "excluded") and not u.pending else None


def _plan_unit(plan: Plan, name: str, ep: EpisodeInfo | None, force: bool) -> PlannedUnit:
    assert plan.store is not None
    key = unit_key(ep.episode_index if ep is not None else None)
    epi = ep.episode_index if ep is not None else None
    upstream = plan.upstream_units(name, epi)
    digests = plan.digests_for(name, upstream, planned_digests)
    if digests is None:  # an upstream unit runs first: this one is decided when it is done
        waits = sorted(n for n, u in upstream.items() if (any(x.status == "run" for x in u.values()) if isinstance(u, dict) else u.status == "run"))
        why_ = f"after {', '.join(waits)} (kept if the output it reads comes out the same)" if waits else "upstream not available"
        return PlannedUnit(name, key, epi, "", {"upstream": None}, "run", why_, pending=True, forced=force)
    inputs, fp = plan.unit_inputs(name, ep, digests)
    seen = key in plan.present.get(name, {key})
    rec = load_record_named(plan.store, name, key, fp) if seen else None
    if rec is not None and not force:
        d = record_digests(rec)
        if rec.get("excluded"):
            if plan.config.on_bad_episode == "exclude":
                return PlannedUnit(name, key, epi, fp, inputs, "excluded", rec["excluded"], digests=d)
            return PlannedUnit(name, key, epi, fp, inputs, "run", f"excluded earlier ({rec['excluded']}); on_bad_episode is 'fail'")
        return PlannedUnit(name, key, epi, fp, inputs, "cached", "", digests=d)
    reason = "--force" if (force and rec is not None) else why(plan.store.latest_other_record(name, key, fp) if seen else None, inputs)
    return PlannedUnit(name, key, epi, fp, inputs, "run", reason, forced=force)


def load_record_named(store: UnitStore, stage: str, key: str, fp: str) -> dict[str, Any] | None:
    """``store.load_record``; a damaged record is a ConfigError naming its file (planning
    stops before anything runs: the user decides whether to remove the unit)."""
    try:
        return store.load_record(stage, key, fp)
    except DataError as e:
        raise ConfigError(str(e)) from None


__all__ = ["Plan", "PlannedUnit", "build_plan", "record_digests", "upstream_digest", "RECORD"]
