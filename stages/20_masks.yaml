name: masks
impl: focal_prep.stages.masks:MasksStage
unit: episode
needs: [ingest]
resources: {cpus: 1, gpus: 0, memory_gb: 2}
libraries: [numpy]  # the mask source adds its own (its registry line in config.py)
description: Per-(frame, view, entity) binary masks of every entity of the episode's task, in the dataset's orientation, bit-packed, with QA figures.
