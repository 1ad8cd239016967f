"""The synthetic cohort generator (``calyxcheck synth``): anatomies, phantoms, videos, EM tracks,
calibration images and annotations with their ground truth (docs/synthetic.md)."""

from __future__ import annotations

__all__ = ["parse_seeds"]


def parse_seeds(text: str) -> list[int]:
    """Seeds written as a benchmark's command line takes them: ``"3"``, ``"0-9"``,
    ``"1,4-6"`` -> [3], [0, ..., 9], [1, 4, 5, 6] (ranges inclusive).

    Raises ValueError naming the text when a part is not an integer or an ascending range."""
    out: list[int] = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b if sep else a)
        except ValueError:
            raise ValueError(f"seeds {text!r}: {part!r} is not N or N-M") from None
        if hi < lo:
            raise ValueError(f"seeds {text!r}: the range {part!r} runs backwards")
        out += list(range(lo, hi + 1))
    return out
