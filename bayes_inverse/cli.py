"""argparse types for the command lines' numbers: a value out of range is argparse's clear
error (``expected a positive integer (>= 1), got '0'``), never a silent default."""
from __future__ import annotations

import argparse
import math


def _number(kind: type, low: float, strict: bool, what: str):
    """An argparse ``type``: ``kind`` (int or float), finite, ``> low`` (``strict``) or ``>= low``."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not math.isfinite(value) or (value <= low if strict else value < low):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = what  # argparse names the type in its messages
    return parse


positive_int = _number(int, 0, True, "a positive integer (>= 1)")
non_negative_int = _number(int, 0, False, "a non-negative integer (>= 0)")
positive_float = _number(float, 0.0, True, "a positive finite number (> 0)")
non_negative_float = _number(float, 0.0, False, "a non-negative finite number (>= 0)")
