"""Errors a procedure request can end in (besides a wrong state)."""


class RequestError(Exception):
    """A request that is well-formed but cannot be served (the API answers 409)."""
