"""Which bodies of a MuJoCo scene belong to which entity (pure; the ``replay`` mask source).

An episode's entities are its task's (the task manifest). Each resolves to bodies, with their
whole subtrees (a drawer's handle, a fixture's doors):

- configured prefixes (``stages.masks.entities: {red_cube: [cubeA_]}``): every body whose name
  starts with one of them;
- otherwise the entity is an instance name, as LIBERO and robosuite name bodies: the body
  called ``<name>`` or ``<name>_main`` (robosuite's root body of an object or fixture), else
  every body whose name starts with ``<name>_`` (``akita_black_bowl_1`` ->
  ``akita_black_bowl_1_main``; ``_1`` never takes ``_10``, RoboCasa's ``obj`` never takes
  ``obj_container_main``). The instance name is the entity's alias where the episode's metadata
  gives one (RoboCasa: ``ep_meta["fixture_refs"]``, task reference -> fixture name:
  ``sink`` -> ``sink_main_group``), else the entity's own name;
- otherwise a site of that name (a LIBERO region: ``wooden_cabinet_1_top_region``) gives the
  body that holds it (the drawer ``wooden_cabinet_1_cabinet_top``).

When several entities claim a body (a cabinet and its drawer), the most specific claim wins: a
longer matching prefix beats a shorter one, a site's own body beats any prefix, and a claim on
a body beats one inherited from an ancestor of equal specificity. Two entities with the same
claim on the same body are an error, as is an entity that ends up with no body.

Scene names come from the compiled model (run time) or from the model XML (plan time, without
compiling or finding any asset), through the same resolver.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneNames:
    bodies: tuple[str, ...]  # body id -> name ("" when unnamed); 0 is the world
    parents: tuple[int, ...]  # body id -> parent body id (parents come first)
    sites: dict[str, int]  # site name -> body id
    cameras: tuple[str, ...]

    @classmethod
    def from_model(cls, model) -> "SceneNames":
        import mujoco

        def name(kind, i: int) -> str:
            return mujoco.mj_id2name(model, kind, i) or ""

        return cls(
            tuple(name(mujoco.mjtObj.mjOBJ_BODY, b) for b in range(model.nbody)),
            tuple(int(p) for p in model.body_parentid),
            {name(mujoco.mjtObj.mjOBJ_SITE, s): int(model.site_bodyid[s]) for s in range(model.nsite) if name(mujoco.mjtObj.mjOBJ_SITE, s)},
            tuple(name(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in range(model.ncam)),
        )

    @classmethod
    def from_xml(cls, xml: str) -> "SceneNames":
        """Body tree, sites and cameras of a flat MJCF (as ``MjModel.get_xml()`` and
        robosuite write it: no includes), in MuJoCo's body order (depth first)."""
        root = ET.fromstring(xml)
        bodies, parents, sites, cameras = ["world"], [0], {}, []
        world = root.find("worldbody")

        def visit(el, body_id: int) -> None:
            for child in el:
                if child.tag == "body":
                    bodies.append(child.attrib.get("name", ""))
                    parents.append(body_id)
                    visit(child, len(bodies) - 1)
                elif child.tag == "site" and child.attrib.get("name"):
                    sites[child.attrib["name"]] = body_id
                elif child.tag == "camera":
                    cameras.append(child.attrib.get("name", ""))
                elif child.tag == "frame":  # MJCF frames group children without a body of their own
                    visit(child, body_id)

        if world is not None:
            visit(world, 0)
        return cls(tuple(bodies), tuple(parents), sites, tuple(cameras))


class EntityResolutionError(ValueError):
    def __init__(self, entity: str, message: str) -> None:
        self.entity = entity
        super().__init__(message)


def default_rule(entity: str, alias: str | None = None) -> str:
    n = alias or entity
    return f"instance name {n!r} (a body named '{n}' or '{n}_main', else starting with '{n}_'), else the body holding site {entity!r}"


def resolve(scene: SceneNames, entities: list[str], prefixes: dict[str, list[str]], aliases: dict[str, str] | None = None) -> tuple[np.ndarray, dict[str, dict]]:
    """Per body: entity index + 1 (0: none), and per entity how it resolved
    (``{"rule", "bodies": [names it won]}``). ``prefixes`` are the configured overrides,
    ``aliases`` the episode's entity -> instance name map (RoboCasa's fixture references)."""
    aliases = aliases or {}
    n = len(scene.bodies)
    claims: list[list[tuple[float, int]]] = [[] for _ in range(n)]  # body -> [(specificity, entity index)]
    how: dict[str, dict] = {}
    for i, e in enumerate(entities):
        if e in prefixes:
            hit = [(b, float(max(len(p) for p in prefixes[e] if name.startswith(p))))
                   for b, name in enumerate(scene.bodies) if b > 0 and any(name.startswith(p) for p in prefixes[e])]
            rule = f"prefixes {prefixes[e]}"
            if not hit:
                raise EntityResolutionError(e, f"entity {e!r}: no body name starts with {prefixes[e]}")
        else:
            inst = aliases.get(e, e)
            hit = [(b, len(inst) + 0.5) for b, name in enumerate(scene.bodies) if b > 0 and name in (inst, inst + "_main")]
            rule = "instance name" if inst == e else f"instance name {inst!r} (episode metadata)"
            if not hit:
                hit = [(b, float(len(inst))) for b, name in enumerate(scene.bodies) if b > 0 and name.startswith(inst + "_")]
            if not hit and e in scene.sites and scene.sites[e] > 0:
                b = scene.sites[e]
                hit, rule = [(b, len(scene.bodies[b]) + 1.0)], f"site {e!r} on body {scene.bodies[b]!r}"
            if not hit:
                what = f"{e!r} (instance {inst!r})" if inst != e else repr(e)
                raise EntityResolutionError(e, f"entity {what}: no body is named {inst!r} or starts with '{inst}_', and no site is named {e!r}")
        for b, spec in hit:
            claims[b].append((spec, i))
        how[e] = {"rule": rule, "bodies": []}
    own = np.zeros(n, np.int64)
    own_spec = np.full(n, -1.0)
    for b, cl in enumerate(claims):
        if not cl:
            continue
        top = max(s for s, _ in cl)
        winners = sorted({i for s, i in cl if s == top})
        if len(winners) > 1:
            raise EntityResolutionError(entities[winners[0]], f"body {scene.bodies[b]!r} matches both {entities[winners[0]]!r} and "
                                        f"{entities[winners[1]]!r} equally; give one of them more specific prefixes in stages.masks.entities")
        own[b], own_spec[b] = winners[0] + 1, top
    label = np.zeros(n, np.int64)
    spec = np.full(n, -1.0)
    for b in range(1, n):  # parents come before children in MuJoCo's body order
        p = scene.parents[b]
        inherited, inherited_spec = (label[p], spec[p]) if p > 0 else (0, -1.0)
        if own[b] and own_spec[b] >= inherited_spec:
            label[b], spec[b] = own[b], own_spec[b]
        else:
            label[b], spec[b] = inherited, inherited_spec
    for b in range(1, n):
        if label[b] and own[b] == label[b]:
            how[entities[label[b] - 1]]["bodies"].append(scene.bodies[b])
    for e in entities:
        if not (label == entities.index(e) + 1).any():
            raise EntityResolutionError(e, f"entity {e!r}: every body it matches belongs to a more specific entity")
    return label, how
