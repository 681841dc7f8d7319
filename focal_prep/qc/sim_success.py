"""Success of a simulator episode: the task manifest's ``success_when`` relations (``on(a, b)``,
``in(a, b)``, ``open(x)``, ``close(x)``; LIBERO's BDDL goal predicates) hold on its last frame,
judged with the ``sim-events`` annotator's rules on the recorded MuJoCo states (contacts and
poses, no rendering; docs/annotations.md). Imported only by runs that use it.
"""

from __future__ import annotations

from typing import Any

from ..config import SimEventsAnnotatorParams, parse_event
from ..errors import ConfigError, DataError

RELATIONS = ("on", "in", "open", "close")


def event_key(text: str) -> str:
    kind, args = parse_event(text)
    if kind not in RELATIONS:
        raise ConfigError(f"success_when {text!r}: a success condition is a relation that holds at the end ({', '.join(RELATIONS)}), "
                          f"not the event {kind!r}")
    return f"{kind}({', '.join(args)})"


def annotator_for(config: Any):
    """The sim-events annotator whose rules judge success: the configured one, else one with
    the ``replay`` mask source's raw-state settings."""
    from ..annotators.sim_events import SimEventsAnnotator

    p = config.stages.annotate
    if p is None or getattr(p, "annotator", None) != "sim-events":
        p = SimEventsAnnotatorParams(annotator="sim-events")
    return SimEventsAnnotator(p, config)


def sim_success(annotator: Any, source: Any, episode: Any, success_when: list[str]) -> dict[str, Any]:
    """{"value": all conditions hold at the last frame, "conditions": {condition: bool}, ...}."""
    from ..annotators.sim_events import relations

    keys = {c: event_key(c) for c in success_when}
    facts, info = annotator.facts(source, episode)
    rel = relations(facts, annotator.p)
    held: dict[str, bool] = {}
    for text, key in keys.items():
        if key not in rel:
            kind = key.split("(", 1)[0]
            why = "has no limited hinge or slide joint" if kind in ("open", "close") else "is not an entity of stages.annotate.entities"
            raise DataError(f"success_when {text!r}: an entity of it {why}", episode=episode.episode_index, field="success_when")
        held[text] = bool(rel[key][-1])
    return {"value": all(held.values()), "source": "sim-events", "conditions": held, "raw": info.get("raw")}
