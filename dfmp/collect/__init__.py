"""Data collection: leaders (Gello, scripted), teleop bridge, cameras, MCAP recorder, zarr export,
replay, recovery.

Components (plain classes, no I/O of their own): ``leaders`` (:class:`~dfmp.collect.leaders.Leader`),
``teleop.TeleopBridge``, cameras (:mod:`dfmp.robots.cameras`), ``recorder.EpisodeRecorder``,
``export`` (``episode_arrays``, ``DatasetWriter``), ``recover.recover``. Ways to run them:
``lockstep`` (one process on sim time), ``nodes`` + ``live`` (processes over Zenoh, with the sim node of
:mod:`dfmp.sim.node`), both through the one episode loop of ``loop``; ``session.run_collect``
(what ``dfmp collect`` calls); ``replay_robot`` (``dfmp replay --real``).

May import: `dfmp`, `robots`, `sim`. Never `deploy`.
"""
