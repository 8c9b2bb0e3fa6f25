def echo() -> None:
    """(being written)"""

