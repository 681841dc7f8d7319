name: ingest
impl: focal_prep.stages.ingest:IngestStage
unit: episode
needs: []
resources: {cpus: 1, gpus: 0, memory_gb: 2}
libraries: [numpy, pyarrow]  # the decoder's (av, pillow, torchcodec) are added when decode_check is on
description: Check one episode (frame indices, timestamps, cameras, decodable frames) and record its index entry.
