"""Waiting for a condition (never a fixed sleep): shared by the process and network tests."""

import time


def wait_for(cond, timeout: float, what: str, poll_s: float = 0.02) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll_s)
