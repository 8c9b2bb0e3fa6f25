"""Data collection: leaders (Gello, scripted), teleop bridge, cameras, MCAP recorder, zarr export,
replay, recovery.

May import: `dfmp`, `robots`, `sim`, `train.data` formats. Never `deploy`.
"""
