"""TOML reading on every Python piezolin supports: the standard library's ``tomllib`` from 3.11,
its ``tomli`` original before (a dependency on those versions)."""

import sys

if sys.version_info >= (3, 11):
    from tomllib import TOMLDecodeError, loads
else:  # pragma: no cover - exercised by `make test`'s check on the oldest Python
    from tomli import TOMLDecodeError, loads

__all__ = ["TOMLDecodeError", "loads"]
