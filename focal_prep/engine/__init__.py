"""The staged DAG engine: stage definitions, fingerprints, a unit store, a planner, executors.

Stages say *what* a unit of work computes (``focal_prep.stages``); executors say *how* units
run (in-process, local processes, later Ray). Neither knows about the other.
"""

from .stage import Stage, StageSpec, UnitContext, load_stage_specs
from .planner import Plan, PlannedUnit, build_plan
from .runner import RunReport, run_plan

__all__ = [
    "Plan",
    "PlannedUnit",
    "RunReport",
    "Stage",
    "StageSpec",
    "UnitContext",
    "build_plan",
    "load_stage_specs",
    "run_plan",
]
