"""Fixtures shared by the hardware tests."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import pytest


@pytest.fixture
def close_after() -> Iterator[Callable[[Any], Any]]:
    """``close_after(thing)`` returns ``thing`` and closes it when the test ends, the last
    made first, whether or not an earlier close fails: a driver before the device it talks
    to, so no port is left open for the next test."""
    with contextlib.ExitStack() as stack:
        yield lambda thing: stack.enter_context(contextlib.closing(thing))
