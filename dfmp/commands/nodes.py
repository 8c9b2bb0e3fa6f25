def nodes() -> None:
    """(being written)"""

