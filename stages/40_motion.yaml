name: motion
impl: focal_prep.stages.motion:MotionStage
unit: episode
needs: [ingest, masks]
resources: {cpus: 1, gpus: 0, memory_gb: 2}  # defaults; the configured teacher's registry line (config.py) says its own
libraries: [numpy]  # plus the decoder's and the configured teacher's
description: The motion teacher on one clip per anchor frame (time index 0); per (anchor, atom) coverage-weighted feature sums and masses. Independent of annotations.
