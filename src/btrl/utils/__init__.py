"""Small helpers shared across btrl (file I/O)."""

from btrl.utils.io import atomic_open, atomic_write_bytes, is_temporary

__all__ = ["atomic_open", "atomic_write_bytes", "is_temporary"]
