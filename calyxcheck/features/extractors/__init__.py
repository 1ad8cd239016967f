"""Extractor backends: one :class:`~calyxcheck.features.base.Extractor` subclass per file."""
