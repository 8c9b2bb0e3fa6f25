"""Deployment: policy node, chunk scheduler, 30 Hz controller, lock-step evaluation.

May import: `dfmp`, `robots`, `sim`, `train`. Never `collect`.
"""
