"""Store upkeep: ``vtdata rm``, ``merge``, ``resplit`` and ``migrate`` and their Python API
(:mod:`vtdata.upkeep.ops`); docs/upkeep.md shows both."""

from vtdata.upkeep.ops import Report, UpkeepError, merge_stores, migrate, remove_sessions, resplit

__all__ = ["Report", "UpkeepError", "merge_stores", "migrate", "remove_sessions", "resplit"]
