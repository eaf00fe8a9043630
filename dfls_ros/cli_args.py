"""Argument types shared by the command lines (argparse ``type=``): a bad value is argparse's
usage error (exit 2) naming the option, never a traceback from deep in the run."""

from __future__ import annotations

import argparse

__all__ = ["seed"]


def seed(text: str) -> int:
    """A random seed: an integer >= 0 (numpy's generators take no negative seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid seed {text!r}: an integer >= 0") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"invalid seed {value}: an integer >= 0")
    return value
