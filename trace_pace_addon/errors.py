"""The engine's user-facing error type, at the bottom of the import graph so that any stage (the planner's
sampler, the asset checks, locked agents) can raise it without importing the pipeline above it."""
from __future__ import annotations

import pickle
import zipfile


class PipelineError(RuntimeError):
    """A stage could not run (missing weights, unknown planner); the message says what to do."""


# what a damaged file raises (torch's weights-only unpickler and numpy's zip reader included)
UNREADABLE = (OSError, EOFError, ValueError, KeyError, RuntimeError, TypeError, IndexError, zipfile.BadZipFile,
              pickle.UnpicklingError)


def unreadable_asset(what: str, path, error: Exception, restore: str) -> PipelineError:
    """The one-line error for a bundled file that exists but cannot be read (truncated, bit-flipped, wrong keys)."""
    return PipelineError(f"{what} {str(path)!r} cannot be read ({type(error).__name__}); {restore}")
