"""Recorded episodes in the LeRobot dataset layout v3.0, written and read without the ``lerobot`` package.

Layout under a dataset root::

    meta/info.json                                   schema, fps, path templates, totals
    meta/stats.json                                  per-feature min/max/mean/std/count over the dataset
    meta/tasks.parquet                               task string (index "task") -> task_index
    meta/episodes/chunk-XXX/file-XXX.parquet         one row per episode: length, tasks, data/video file pointers,
                                                     per-episode video from/to timestamps, per-episode stats
    data/chunk-XXX/file-XXX.parquet                  frames of many episodes, one row group per episode
    videos/observation.images.<cam>/chunk-XXX/file-XXX.mp4   frames of many episodes, concatenated

Per-frame columns are LeRobot's (``observation.state``, ``action``, ``timestamp``, ``frame_index``,
``episode_index``, ``index``, ``task_index``) plus this project's ground truth from the twin, named with a ``_gt``
suffix so that they are never mistaken for labels a pipeline produced: ``subtask_gt`` (string, "" for none),
``subtask_index_gt`` (index into ``vocabulary.load().all_texts``, -1 for none), ``anomaly_gt`` (bool) and
``fault_gt`` (fault kind, "" for none). The annotation pipeline writes ``subtask_<source>`` /
``subtask_index_<source>`` columns of the same format beside them with ``writeback.write_subtask_labels``;
readers pick a source with ``reader.Episode.subtask``. A simulator may also record LeRobot's
``observation.environment_state`` (``DatasetConfig.environment_names``; the twin: each object's position and how
upright it stands), a training target such as an auxiliary loss's, never a policy input.

Video frames are streamed to one encoder per camera as they arrive, so memory stays flat over a long collection;
only an episode's low-dimensional rows are held until the episode ends.

Every episode is committed as it ends, so a recording killed at any moment keeps every finished episode; the one
it was recording is dropped and reported.

Modules: ``columns`` (paths, column names, features, the recording config), ``stats`` (running statistics),
``writer`` (``DatasetWriter``), ``reader`` (``LeRobotDataset``, ``DatasetUnion``), ``writeback`` (label columns
added after recording), ``pack`` (an episode's own files packed into shared ones), ``recording`` (the mark of an
episode being recorded, and what a killed recording leaves).
"""
