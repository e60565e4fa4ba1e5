"""Warnings the fits raise."""


class IdentifiabilityWarning(UserWarning):
    """Some parameters are not determined by the data."""
