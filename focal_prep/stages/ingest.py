"""ingest: check one episode of the source and record its index entry.

Rows must be frames 0..T-1 with timestamps that agree with fps; every configured camera must
exist and (with ``decode_check``) decode to the declared size. Writes ``episode.json``.
"""

from __future__ import annotations

from typing import Any

from ..atomic import write_json_atomic
from ..config import RunConfig
from ..engine import Stage, UnitContext
from .common import DECODER_MODULE, decode_libraries


class IngestStage(Stage):
    name = "ingest"
    version = "1"

    def code_modules(self, config: RunConfig) -> list[str]:
        return [type(self).__module__, DECODER_MODULE]

    def libraries(self, config: RunConfig, spec) -> list[str]:
        return sorted({*spec.libraries, *(decode_libraries(config) if config.stages.ingest.decode_check else [])})

    def params(self, config: RunConfig) -> dict[str, Any]:
        views = list(dict.fromkeys([*config.views.geometry, config.views.motion]))
        return {
            "views": views,
            "decode_check": config.stages.ingest.decode_check,
            "timestamp_tolerance_s": config.dataset.timestamp_tolerance_s,
            "video_backend": self._backend(config),  # decoders may differ in the last bit of a pixel
        }

    @staticmethod
    def _backend(config: RunConfig) -> str:
        from ..sources.decode import torchcodec_available

        b = config.dataset.video_backend
        return ("torchcodec" if torchcodec_available() else "pyav") if b == "auto" else b

    def check(self, config: RunConfig, episodes) -> None:
        from ..sources import source_for

        src = source_for(config)
        for view in dict.fromkeys([*config.views.geometry, config.views.motion]):
            src.camera(view)  # a DataError naming info.json and the key

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        ep, src = ctx.episode, ctx.source
        assert ep is not None
        src.check_rows(ep)
        decoded = 0
        for view in ctx.params["views"]:
            src.camera(view)  # raises naming the key when the dataset lacks it
            if ctx.params["decode_check"]:
                decoded += len(src.frames(ep, view))
        rec = ep.summary() | {"split": ctx.config.split.split_of(ep.episode_index), "views": ctx.params["views"]}
        write_json_atomic(ctx.out_dir / "episode.json", rec)
        return {"frames": ep.length, "decoded_frames": decoded}  # records hold no timings: same inputs, same bytes
