name: geometry
impl: focal_prep.stages.geometry:GeometryStage
unit: episode
needs: [ingest, annotate, masks]
# VGGT-1B on a GPU: ~2 GB for 2 views; the CPU reference teacher needs no GPU.
resources: {cpus: 2, gpus: 1, memory_gb: 8}
description: Eq. 1 geometry targets for the subtask, task and full scopes from one teacher pass per frame.
