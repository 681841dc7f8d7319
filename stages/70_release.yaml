name: release
impl: focal_prep.stages.release:ReleaseStage
unit: dataset
needs: [ingest, annotate, masks, qc, geometry, motion, pool, stats]
resources: {cpus: 1, gpus: 0, memory_gb: 4}
libraries: [numpy, pyarrow]
description: The immutable versioned release directory (manifest, row table, statistics, target shards).
