"""Pluggable components: one registry per kind (mask sources, annotators, teachers).

A registry maps a backend's name to its config class (whose ``Literal`` discriminator field
holds the name) and its implementation ("module:Class", imported on first use so that reading
a config stays light). The config field of a component kind is the pydantic discriminated
union the registry builds (``Registry.field_type``), so dispatch is a dictionary lookup, never
an if/elif on a name. A new backend is one module, one config class and one registry line.

Each registry line also says which ``focal-prep`` extra installs what the backend imports and
which import names those are; ``require_installed`` checks them at plan time (with
``importlib.util.find_spec``, without importing anything) and says what to ``pip install``.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, ClassVar, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from .errors import ConfigError

log = logging.getLogger("focal_prep")


class ResourceOverride(BaseModel):
    """``resources:`` on a component: what one of its units asks of a machine, overriding the
    backend's defaults field by field. How, not what: never part of a fingerprint."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    cpus: float | None = Field(None, gt=0)
    gpus: float | None = Field(None, ge=0, description="GPUs per unit (a fraction shares one GPU between units)")
    memory_gb: float | None = Field(None, gt=0)
    concurrency: int | None = Field(None, ge=1, description="units one worker runs at once (threads; for I/O-bound backends such as a VLM server client)")

    def values(self) -> dict[str, Any]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class ComponentParams(BaseModel):
    """Base of every backend's config class. A component kind has one direct subclass holding
    the fields all its backends share (e.g. ``review`` for annotators); each backend's class
    adds its ``Literal`` discriminator and its own fields."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    discriminator: ClassVar[str] = "kind"

    resources: ResourceOverride | None = Field(None, description="what one unit asks of a machine (cpus, gpus, memory_gb, concurrency); defaults per backend")

    def unit_concurrency(self) -> int:
        """How many of this backend's units one worker may run at once (threads). 1: CPU- or
        GPU-bound backends; an I/O-bound client (a model server's) says more."""
        return 1

    @classmethod
    def _common_base(cls) -> type["ComponentParams"]:
        for base in cls.__mro__:
            if ComponentParams in base.__bases__:
                return base
        return cls

    def own_params(self) -> dict[str, Any]:
        """This backend's own fields as JSON (without the discriminator and the kind's shared
        fields): what a backend's identity records, the same in flat and legacy configs."""
        base = type(self)._common_base()
        shared = {type(self).discriminator, "resources", *(base.model_fields if base is not type(self) else ())}
        return self.model_dump(mode="json", exclude=shared)


@dataclass(frozen=True)
class Backend:
    """One registry line: what a backend is, what it needs installed, what its results depend
    on (its code and libraries: they enter the fingerprints of the stage that runs it, and no
    other backend's do) and what one of its units asks of a machine."""

    params: type[ComponentParams]  # its config class
    impl: str  # "module:Class" of the implementation, imported on first use
    extra: str | None = None  # the focal-prep extra that installs what it imports
    needs: tuple[str, ...] | Callable[[Any], tuple[str, ...]] = ()  # import names (or params -> names)
    hint: str = ""  # said after the install command (e.g. a package that is on no index)
    # distributions whose versions change this backend's numbers (or params -> names)
    libraries: tuple[str, ...] | Callable[[Any], tuple[str, ...]] = ()
    # more focal_prep modules whose code its results depend on, beyond ``impl``'s module and what
    # that imports (found by reading imports): modules it loads by name
    modules: tuple[str, ...] = ()
    # what one unit asks of a machine: Resources fields (or params -> fields); the user's
    # ``resources:`` on the component overrides them field by field
    resources: dict[str, Any] | Callable[[Any], dict[str, Any]] = field(default_factory=dict)
    decodes: bool = False  # reads the dataset's frames: the decoder's libraries count too

    @property
    def module(self) -> str:
        return self.impl.partition(":")[0]

    def code_modules(self) -> list[str]:
        return [self.module, *self.modules]

    def library_names(self, params: Any) -> tuple[str, ...]:
        return tuple(self.libraries(params) if callable(self.libraries) else self.libraries)

    def default_resources(self, params: Any) -> dict[str, Any]:
        return dict(self.resources(params) if callable(self.resources) else self.resources)

    def load(self) -> type:
        mod, _, cls = self.impl.partition(":")
        return getattr(importlib.import_module(mod), cls)

    def required_modules(self, params: Any) -> tuple[str, ...]:
        return tuple(self.needs(params) if callable(self.needs) else self.needs)


class Registry:
    """The backends of one component kind, keyed by the name its discriminator field takes.

    ``legacy_blocks`` maps the per-backend block keys of the old nested form
    (``{source: sim, sim: {sidecar: ...}}``) to backend names: such a config is lifted into
    the flat form before validation, so existing configs keep running."""

    def __init__(self, what: str, discriminator: str, backends: dict[str, Backend], *, default: str | None = None,
                 legacy_blocks: dict[str, str] | None = None) -> None:
        for name, b in backends.items():
            field = b.params.model_fields.get(discriminator)
            if field is None or field.default != name:
                raise TypeError(f"{b.params.__name__}: needs `{discriminator}: Literal[{name!r}] = {name!r}`")
        self.what, self.discriminator, self.backends = what, discriminator, backends
        self.default, self.legacy_blocks = default, dict(legacy_blocks or {})
        self._warned = False

    @property
    def names(self) -> list[str]:
        return sorted(self.backends)

    def __contains__(self, name: str) -> bool:
        return name in self.backends

    def __getitem__(self, name: str) -> Backend:
        return self.backends[name]

    def backend_of(self, params: Any) -> Backend:
        name = getattr(params, self.discriminator)
        if name not in self.backends:
            raise ConfigError(f"unknown {self.what} {name!r} (one of: {', '.join(self.names)})")
        return self.backends[name]

    def implementation(self, params: Any) -> type:
        """The backend's class (its module imported now, not when the config was read)."""
        return self.backend_of(params).load()

    def field_type(self) -> Any:
        """``Annotated[Union[...], Field(discriminator=...)]`` of every registered config class,
        behind a before-validator that fills the default name and lifts the legacy form."""
        union = Union[tuple(b.params for b in self.backends.values())]  # noqa: UP007 (built at run time)
        return Annotated[Annotated[union, Field(discriminator=self.discriminator)], BeforeValidator(self.lift)]

    def lift(self, value: Any) -> Any:
        if not isinstance(value, dict):
            return value
        out = dict(value)
        if self.default is not None:
            out.setdefault(self.discriminator, self.default)
        blocks = [k for k in self.legacy_blocks if k in out]
        if not blocks:
            return out
        if not self._warned:
            log.debug("config: %s given in the nested form (%s); the flat form puts its fields beside `%s:`", self.what, ", ".join(blocks), self.discriminator)
            self._warned = True
        name = out.get(self.discriminator)
        for key in blocks:
            block = out.pop(key)
            if self.legacy_blocks[key] != name or block is None:
                continue  # another backend's block: accepted and unused, as before
            if not isinstance(block, dict):
                raise ValueError(f"`{key}:` must be a mapping of the {self.what}'s parameters")
            clash = sorted(k for k in block if k in out and out[k] != block[k])
            if clash:
                raise ValueError(f"{', '.join(clash)} given both beside `{self.discriminator}:` and in `{key}:` with different values (it is one field now)")
            out.update(block)
        return out


def missing_extra_error(field: str, registry: Registry, name: str, missing: list[str]) -> ConfigError:
    """The one wording of "install this extra" (plan time and, as a fallback, import time)."""
    b = registry[name]
    what = f"{field}: {registry.what} {name!r} needs {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} not installed"
    install = f": pip install 'focal-prep[{b.extra}]'" if b.extra else ""
    return ConfigError(what + install + (f"; {b.hint}" if b.hint else ""))


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a module without a spec
        return False


def require_installed(field: str, registry: Registry, params: Any) -> None:
    """Plan-time check that the configured backend's modules can be imported (nothing is
    imported): a missing one is a ConfigError naming ``field``, the backend and the extra."""
    b = registry.backend_of(params)
    missing = [m for m in b.required_modules(params) if not _installed(m)]
    if missing:
        raise missing_extra_error(field, registry, getattr(params, registry.discriminator), missing)


def extras_table(*registries: Registry) -> dict[str, dict[str, Any]]:
    """backend name -> {"extra", "modules"} over the given registries (for docs and tests)."""
    return {name: {"extra": b.extra, "modules": b.needs if not callable(b.needs) else "depends on its parameters"}
            for r in registries for name, b in r.backends.items()}
