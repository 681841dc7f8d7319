name: geometry
impl: focal_prep.stages.geometry:GeometryStage
unit: episode
needs: [ingest, masks]
resources: {cpus: 1, gpus: 0, memory_gb: 2}  # defaults; the configured teacher's registry line (config.py) says its own
libraries: [numpy]  # plus the decoder's and the configured teacher's
description: The geometry teacher on all views of every frame; per (frame, view, atom) coverage-weighted feature sums and masses. Independent of annotations.
