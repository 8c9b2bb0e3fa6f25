"""Reproduce the seed paper's claims on the sim tasks: ``dfmp bench paper [--quick]`` → ``BENCHMARKS.md``.

One module per study, each with ``run(cfg, ws) -> StudyResult`` registered by :func:`dfmp.bench.paper.study.study`:

    tokenizers      reconstruction error vs vocabulary (Fig. 6); success of Bin / Quantile / KD-Tree
    multimodality   rollouts from one ``avoid`` state: left / right / failed, end-effector paths (Fig. 5)
    success         ``pick_place`` and ``avoid`` success, best and mean of the last 3 checkpoints (Table 1)
    convergence     success against training step, DFMP and Diffusion on ``pick_place`` (Fig. 7)
    speed           chunk inference latency at the paper's network size, as ratios to DFMP (Fig. 9)
    systems         bus, recorder and controller figures of ``python -m dfmp.bench`` in one table

Datasets, checkpoints and evaluations are cached under ``runs/paper/<profile>/``
(:class:`dfmp.bench.paper.workspace.Workspace`), so a re-run only does what is missing. The profile
(``tiny`` pipeline check, ``quick`` ≈ 1 h on 2 CPU cores, ``full`` sized for a GPU) is in
:mod:`dfmp.bench.paper.config`; :mod:`dfmp.bench.paper.report` writes the Markdown.

This package has no ``run()`` of its own: ``python -m dfmp.bench`` is for the speed benchmarks.
"""
