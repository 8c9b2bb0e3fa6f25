"""MuJoCo scenes, tasks with success checks, scripted experts, offscreen rendering.

May import: the spine (`dfmp`) and `robots`. Never `train`, `collect` or `deploy`.
"""
