name: motion
impl: focal_prep.stages.motion:MotionStage
unit: episode
needs: [ingest, annotate, masks]
resources: {cpus: 2, gpus: 1, memory_gb: 8}
description: Eq. 3 future-motion targets at time index 0 of each clip, for the three scopes.
