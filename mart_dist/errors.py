"""Errors a job reports as a message and a non-zero exit, not a traceback."""


class JobFailed(RuntimeError):
    """A job started and failed; its message says why and what was kept."""
