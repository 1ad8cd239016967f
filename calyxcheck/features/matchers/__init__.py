"""Matcher backends: one :class:`~calyxcheck.features.base.Matcher` subclass per file."""
