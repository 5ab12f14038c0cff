"""HDF5 files that hold all their data inside themselves (``core.untrusted.foreign_objects``, re-exported here
for the readers that import it from the store)."""

from __future__ import annotations

from ..core.untrusted import describe_foreign as describe  # noqa: F401
from ..core.untrusted import foreign_objects  # noqa: F401
