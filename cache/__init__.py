"""The on-disk transport cache (the only code that reads or writes cache files)."""

from translume.errors import CacheError

from .format import (FORMAT_VERSION, ArrayInfo, EntryDamaged, ForeignVersion, make_key)
from .store import ENV_VAR, CacheStore, Entry, EntryInfo, default_root

__all__ = [
    "FORMAT_VERSION",
    "ENV_VAR",
    "ArrayInfo",
    "CacheError",
    "CacheStore",
    "Entry",
    "EntryDamaged",
    "EntryInfo",
    "ForeignVersion",
    "default_root",
    "make_key",
]
