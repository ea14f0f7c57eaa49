"""The one error vocabulary: every error the service reports is a ``CurrentsError`` with a
``code`` (kebab-case, the last part of a problem's ``type``) and a sentence a person can act
on. Which HTTP status each class maps to is decided in one table (``service.api.problems``);
the CLI maps them to exit statuses.
"""

from __future__ import annotations


class CurrentsError(Exception):
    """Base of the service's errors. ``code`` names the problem for machines."""

    code = "error"
    title = "Internal error"

    def __init__(self, message: str, code: str | None = None, **extra: object):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code
        self.extra = extra  # more fields for the problem body (e.g. the metric's field)


class ShapeError(CurrentsError, ValueError):
    """Input that is not a usable shape: empty, NaN coordinates, an index out of range, a
    file that cannot be read (codes such as ``empty``, ``non-finite``, ``unreadable``)."""

    code = "invalid-shape"
    title = "Invalid shape"

    def __init__(self, code: str, message: str):
        super().__init__(message, code)


class UnknownFormat(ShapeError):
    """A file format the readers do not know."""

    title = "Unsupported format"

    def __init__(self, message: str):
        super().__init__("unknown-format", message)


class TooLarge(ShapeError):
    """A shape with more elements than the service's limit (CURRENTS_MAX_ELEMENTS)."""

    title = "Payload too large"

    def __init__(self, message: str, **extra: object):
        super().__init__("too-large", message)
        self.extra = extra  # the estimate that is over the limit, for machines


class Busy(CurrentsError):
    """Too much work is waiting already: try again later (Retry-After)."""

    code, title = "busy", "Service unavailable"


class TooManyJobs(CurrentsError):
    """An owner's queued and running jobs at the limit (CURRENTS_MAX_JOBS_PER_OWNER)."""

    code, title = "too-many-jobs", "Too many requests"


class StoreBusy(CurrentsError):
    """The store is locked by other writers for longer than its timeout: try again."""

    code, title = "store-busy", "Service unavailable"


class StoreFull(CurrentsError):
    """The store's disk is full (or its quota reached): nothing was written."""

    code, title = "store-full", "Insufficient storage"


class MetricError(CurrentsError, ValueError):
    """A metric specification that cannot be used; ``field`` names the culprit."""

    code = "invalid-metric"
    title = "Invalid metric"

    def __init__(self, field: str, message: str):
        super().__init__(message, field=field)
        self.field = field


class IncompatibleShapes(CurrentsError, ValueError):
    """Two shapes a metric cannot compare (a surface and a curve, or a mix that the metric's
    dimension-dependent constants forbid)."""

    code = "incompatible-shapes"
    title = "Incompatible shapes"


class OutOfRange(CurrentsError, ValueError):
    """Numbers beyond what the chosen precision (or float64 at all) can hold: coordinates,
    lengthscales relative to the shapes, or results that would overflow."""

    code = "out-of-range"
    title = "Out of range"


class NotFound(CurrentsError, LookupError):
    """An id that names nothing stored."""

    code = "not-found"
    title = "Not found"

    def __init__(self, what: str, ident: str):
        super().__init__(f"no {what} with id {ident!r}")
        self.what, self.ident = what, ident


class ShapeGone(CurrentsError, LookupError):
    """A shape that a job needs was deleted after the job was submitted."""

    code = "shape-gone"
    title = "Conflict"


class Conflict(CurrentsError):
    """A request that the state of a resource does not allow now (a result before its job
    has finished, cancelling a job that has ended)."""

    code = "conflict"
    title = "Conflict"


class InvalidRequest(CurrentsError, ValueError):
    """A request whose parts do not fit together (an empty matrix, a bad cursor)."""

    code = "invalid-request"
    title = "Invalid request"


class NoDeviceError(CurrentsError, RuntimeError):
    """No usable OpenCL device was found."""

    code = "no-device"
    title = "No OpenCL device"
