"""Exception classes of the source readers (defined at the bottom floor, :mod:`curate.errors`;
re-exported here so ``from curate.sources.errors import ...`` keeps working).

Every message names the file (or dataset) and the problem. ``error_class`` in an
``errors.parquet`` row / a :class:`~curate.sources.base.ListingError` is the class name.
"""
from __future__ import annotations

from curate.errors import (BadMetadata, DuplicateEpisode, EmptySource, LengthMismatch,  # noqa: F401
                           MissingInstruction, MissingMetadata, MissingVideo, NonFiniteFeature, PathEscapes,
                           SourceError, VideoDecodeError)

__all__ = [
    "SourceError", "MissingMetadata", "BadMetadata", "PathEscapes", "MissingVideo",
    "VideoDecodeError", "LengthMismatch", "MissingInstruction", "EmptySource", "DuplicateEpisode",
    "NonFiniteFeature",
]
