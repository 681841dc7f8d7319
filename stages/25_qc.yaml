name: qc
impl: focal_prep.stages.qc:QcStage
unit: episode
needs: [ingest, annotate, masks]
resources: {cpus: 1, gpus: 0, memory_gb: 2}
libraries: [numpy, pyarrow]  # plus the decoder's (frame checks) and mujoco/h5py when it reads simulator states
description: Evidence about one episode (measurements with versions, flags, camera calibration) for the release's quality columns and load-time filters.
