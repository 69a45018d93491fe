"""Errors a user can act on. Their message is the whole story: no traceback is shown for them."""


class SpacetimeError(Exception):
    """Base of every error this add-on reports to a user."""


class CaptureError(SpacetimeError):
    """A capture folder, a calibration file or a joints file is missing or malformed."""


class DatabaseError(SpacetimeError):
    """A pose database is missing, corrupt, or of another format version."""
