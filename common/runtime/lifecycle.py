"""The lifecycle every odomlearn process shares: stop signals, an interruptible session open, the
node's spin loop, teardown in `finally`.

A node is a small class holding its Zenoh entities (ROS 2 demo style) with two methods:
``spin_once()`` does one round of work (drain inboxes, publish, answer queries) and returns False
when the node has finished on its own (a bridge whose recording ended); ``close()`` undeclares
everything. run_node() owns the loop, so SIGINT/SIGTERM always ends it the same way.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Protocol

import zenoh

log = logging.getLogger(__name__)


class Node(Protocol):
    def spin_once(self) -> bool | None: ...

    def close(self) -> None: ...


def install_stop_handlers() -> threading.Event:
    """SIGINT/SIGTERM set the returned event; loops poll it with a timeout (never an untimed wait)."""
    stop = threading.Event()

    def _handler(signum, _frame):
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return stop


def open_session(conf: zenoh.Config, stop: threading.Event, what: str = "the router") -> zenoh.Session | None:
    """zenoh.open, but interruptible: a client waiting for its router blocks inside zenoh.open, where
    Python cannot run signal handlers, so the open runs in a helper thread while this one watches
    the stop event. Returns None if stopped first."""
    box: dict = {}
    done = threading.Event()

    def _open() -> None:
        try:
            box["session"] = zenoh.open(conf)
        except Exception as exc:  # handed to the caller's thread
            box["error"] = exc
        done.set()

    threading.Thread(target=_open, name="zenoh-open", daemon=True).start()
    if not done.wait(0.5):
        log.info("connecting to %s …", what)
    start = next_log = time.monotonic()
    while not done.wait(0.2):
        if stop.is_set():
            log.info("stopped while waiting for %s", what)
            return None
        if time.monotonic() >= next_log + 10.0:
            next_log = time.monotonic()
            log.info("still waiting for %s (%.0f s)", what, next_log - start)
    if "error" in box:
        raise box["error"]
    return box["session"]


MAX_FAILED_SPINS = 20  # consecutive spin_once() exceptions before the node gives up (FATAL, exit 1)


def run_node(
    args,
    make_node: Callable[[zenoh.Session], Node],
    threads: int | None = None,
    user_errors: tuple[type[Exception], ...] = (),
) -> int:
    """Runs one node: stop signals, the session (from the command's Zenoh flags) in a `with`,
    node.spin_once() until SIGINT/SIGTERM or until it returns False, node.close() in `finally`.
    Logging is already set up (common/runtime/cli.parse_args).

    An exception out of spin_once() is logged and counted and the loop goes on (one bad message or
    value must not take a service down); MAX_FAILED_SPINS in a row end the process with exit code 1
    and one ``FATAL:`` line naming the error, which the launcher's crash-loop watch reports.
    user_errors: what make_node() may raise for a user's mistake (no ROS graph, a bad topic map): it
    reaches the caller, which says it in one line (exit 2), instead of a FATAL traceback."""
    from odomlearn.common.runtime import zconf

    if threads is not None and "torch" in sys.modules:  # never import torch for this: robots run without it
        sys.modules["torch"].set_num_threads(threads)  # 1 thread per service: two cores, several processes
    stop = install_stop_handlers()
    session = open_session(zconf.make_config(args), stop)
    if session is None:
        return 0
    code = 0
    with session:
        try:
            node = make_node(session)
        except user_errors:
            raise
        except Exception as exc:
            log.exception("FATAL: cannot start: %s: %s", type(exc).__name__, exc)
            return 1
        keys = getattr(node, "keys", None)
        log.info("%s up%s", type(node).__name__.lower(), f" on {keys.base}" if keys is not None else "")
        failed = 0
        try:
            while not stop.is_set():
                try:
                    if node.spin_once() is False:
                        break
                    failed = 0
                except Exception as exc:
                    failed += 1
                    counters = getattr(node, "counters", None)
                    if counters is not None:
                        counters.add("loop:errors")
                    if failed == 1:
                        log.exception("error in the service loop (carrying on)")
                    if failed >= MAX_FAILED_SPINS:
                        log.error("FATAL: %d failed loop iterations in a row: %s: %s", failed, type(exc).__name__, exc)
                        code = 1
                        break
        finally:
            node.close()
    return code
