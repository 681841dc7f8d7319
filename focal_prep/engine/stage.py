"""What a stage is: a declarative spec (``stages/<name>.yaml``) plus a Python class.

The YAML says where the stage sits in the DAG (``needs``), its unit of work (one episode or
the whole dataset), the resources one unit needs and its implementation. The class says
which resolved parameters the output depends on (``params``) and computes one unit
(``run``). Bump ``version`` whenever a change in the code changes what a unit writes.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ConfigError

if TYPE_CHECKING:
    from ..config import RunConfig
    from ..sources import DatasetSource, EpisodeInfo


class Resources(BaseModel):
    """What one unit asks of a machine. ``concurrency``: how many units of the stage one
    worker process may run at once, in threads (I/O-bound backends: a model server's client)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    cpus: float = 1
    gpus: float = 0
    memory_gb: float = 2
    concurrency: int = Field(1, ge=1)


def component_resources(base: Resources, backend: Any, params: Any) -> Resources:
    """A component stage's unit resources: the stage's declared ones, then the backend's
    defaults (its registry line), then the component's ``unit_concurrency()``, then the user's
    ``resources:`` on the component, field by field."""
    vals = base.model_dump()
    vals.update(backend.default_resources(params))
    vals["concurrency"] = params.unit_concurrency()
    if getattr(params, "resources", None) is not None:
        vals.update(params.resources.values())
    return Resources(**vals)


class StageSpec(BaseModel):
    """One file of ``stages/``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    impl: str = Field(description="module:Class implementing the stage")
    needs: list[str] = Field(default_factory=list)
    unit: Literal["episode", "dataset"] = "episode"
    resources: Resources = Resources()
    libraries: list[str] = Field(default_factory=list, description="distributions whose versions change this stage's own numbers (its backends declare theirs)")
    description: str = ""

    def load_class(self) -> type["Stage"]:
        mod_name, _, cls_name = self.impl.partition(":")
        cls = getattr(importlib.import_module(mod_name), cls_name)
        if cls.name != self.name:
            raise ConfigError(f"stage spec {self.name!r} points to {self.impl}, whose name is {cls.name!r}")
        return cls


def stage_defs_dir() -> Path:
    """The copy of ``stages/`` packaged into the wheel, else ``stages/`` of a source checkout
    (editable installs)."""
    here = Path(__file__).resolve().parent.parent
    for cand in (here / "_stage_defs", here.parent / "stages"):
        if cand.is_dir():
            return cand
    raise ConfigError("stage definitions not found (expected stages/ beside focal_prep/)")


def load_stage_specs(directory: Path | None = None) -> list[StageSpec]:
    """All stage specs in topological order (ties broken by file name), DAG checked."""
    directory = directory or stage_defs_dir()
    specs: dict[str, StageSpec] = {}
    for path in sorted(directory.glob("*.yaml")):
        try:
            spec = StageSpec.model_validate(yaml.safe_load(path.read_text()))
        except ValidationError as e:
            raise ConfigError(f"{path}: invalid stage definition: {e}") from None
        if spec.name in specs:
            raise ConfigError(f"{path}: stage {spec.name!r} is defined twice")
        specs[spec.name] = spec
    for s in specs.values():
        for n in s.needs:
            if n not in specs:
                raise ConfigError(f"stage {s.name!r} needs unknown stage {n!r}")
    order: list[StageSpec] = []
    done: set[str] = set()
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if name in done:
            return
        if name in visiting:
            raise ConfigError(f"stage graph has a cycle through {name!r}")
        visiting.add(name)
        for n in specs[name].needs:
            visit(n)
        visiting.discard(name)
        done.add(name)
        order.append(specs[name])

    for name in specs:
        visit(name)
    return order


@dataclass
class UnitContext:
    """Everything one unit may read. ``out_dir`` is a private temporary folder that the engine
    renames into place after ``run`` returns: a unit never sees or leaves a partial output."""

    stage: str
    config: "RunConfig"
    out_dir: Path
    params: dict[str, Any]
    episode: "EpisodeInfo | None" = None
    episodes: list["EpisodeInfo"] = field(default_factory=list)  # all planned episodes (see `excluded`)
    run_id: str = ""  # the run's lease id: temporaries this unit writes are named after it
    upstream: dict[str, Path] = field(default_factory=dict)  # episode unit: stage -> dir
    upstream_all: dict[str, dict[int, Path]] = field(default_factory=dict)  # dataset unit: stage -> ep -> dir
    upstream_fingerprints: dict[str, Any] = field(default_factory=dict)
    excluded: dict[int, str] = field(default_factory=dict)  # dataset unit: episode -> reason
    fingerprint: str = ""  # this unit's fingerprint (set by the executor)

    @cached_property
    def source(self) -> "DatasetSource":
        from ..sources import source_for

        return source_for(self.config)

    @property
    def log(self) -> logging.LoggerAdapter:
        ep = self.episode.episode_index if self.episode else "-"
        return logging.LoggerAdapter(logging.getLogger("focal_prep"), {"stage": self.stage, "episode": ep})


class Stage:
    """Base class: subclasses set ``name`` and ``version`` and implement ``params``/``run``."""

    name: ClassVar[str]
    version: ClassVar[str] = "1"
    # the files this stage reads from each upstream stage's output: its fingerprint keys on
    # their content (their SHA-256, recorded when that unit was committed), so an upstream
    # unit that runs again and writes the same bytes leaves this stage cached. A stage not
    # listed here: every file of its output, its record's parameters, summary and fingerprint.
    reads: ClassVar[dict[str, tuple[str, ...]]] = {}

    def params(self, config: "RunConfig") -> dict[str, Any]:
        """The resolved parameters this stage's output depends on (JSON-able, path-free:
        hash a file's content instead of naming its path)."""
        return {}

    def check(self, config: "RunConfig", episodes: list["EpisodeInfo"]) -> None:
        """Checks at planning time that fail the whole run early (raise a FocalPrepError),
        e.g. a configured camera that the dataset lacks."""

    def code_modules(self, config: "RunConfig") -> list[str]:
        """The modules whose source this stage's results depend on (their focal_prep imports are
        followed); backends loaded by name (teachers, mask sources) add their module."""
        return [type(self).__module__]

    def libraries(self, config: "RunConfig", spec: "StageSpec") -> list[str]:
        """Distributions whose versions change this stage's numbers: the stage's own
        (``libraries:`` in its YAML) and those of the backend it is configured with."""
        return list(spec.libraries)

    def resources(self, config: "RunConfig", spec: "StageSpec") -> Resources:
        """What one unit asks of a machine: the stage's YAML, or its configured backend's."""
        return spec.resources

    def unit_inputs(self, config: "RunConfig", episode: "EpisodeInfo") -> dict[str, Any]:
        """Extra per-episode inputs to fingerprint (e.g. the hash of a sidecar file)."""
        return {}

    def external_output_missing(self, config: "RunConfig", fingerprint: str) -> str | None:
        """For stages that also write outside the cache (a release): why the cached unit's
        external output is gone, or None when it is in place."""
        return None

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        """Compute one unit into ``ctx.out_dir``; return a small JSON summary for the record."""
        raise NotImplementedError
