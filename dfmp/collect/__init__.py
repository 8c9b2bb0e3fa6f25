"""Data collection: leaders (Gello, scripted), teleop bridge, cameras, MCAP recorder, zarr export,
replay, recovery.

Components (plain classes, no I/O of their own): ``leaders`` (:class:`~dfmp.collect.leaders.Leader`),
``teleop.TeleopBridge``, ``cameras`` (:class:`~dfmp.collect.cameras.Camera`), ``recorder.EpisodeRecorder``,
``export`` (``episode_arrays``, ``DatasetWriter``), ``recover.recover``. Ways to run them:
``lockstep`` (one process on sim time), ``live`` (nodes over Zenoh), ``session.run_collect``
(what ``dfmp collect`` calls).

May import: `dfmp`, `robots`, `sim`. Never `deploy`.
"""
