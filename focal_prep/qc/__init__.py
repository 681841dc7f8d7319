"""Evidence about each episode (issue 29): quality measurements, flags and camera calibration.

- ``measures``: the measurements, pure NumPy (idle ranges, frozen / black / duplicated frames,
  timing, state and action jumps), each with a name and a version (``MEASUREMENTS``), and the
  flags a run config's thresholds turn them into;
- ``cameras``: pinhole camera math (MuJoCo cameras, ROS ``CameraInfo``, projection), pure;
- ``mujoco_cameras``, ``sim_success``: what needs MuJoCo (per-frame camera poses and the end
  effector from recorded states; success relations from the ``sim-events`` rules), imported
  only when a run uses them;
- ``command``, ``report``: ``focal-prep qc`` (table, ``--json``, offline HTML report).

The ``qc`` stage (``focal_prep/stages/qc.py``) runs them per episode; the release stores the
measurements in ``episodes.parquet`` and the idle mask in ``rows.parquet``; loaders filter on
them at load time (``focal_prep.release.predicate``), never at write time.
"""
