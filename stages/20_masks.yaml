name: masks
impl: focal_prep.stages.masks:MasksStage
unit: episode
needs: [ingest, annotate]
resources: {cpus: 1, gpus: 0, memory_gb: 2}
description: Per-(frame, view, entity) binary masks in the dataset's orientation, bit-packed, with QA figures.
