"""The client side: what the launcher, the operator tools, the tests and the benchmark ask of running services."""

from __future__ import annotations

import zenoh


def alive_services(session: zenoh.Session, keys, timeout: float = 1.0) -> set[str]:
    """Names of the services whose liveliness token <base>/alive/<name> is declared now."""
    return {
        str(r.ok.key_expr).rsplit("/", 1)[-1]
        for r in session.liveliness().get(keys.alive("*"), timeout=timeout)
        if r.ok is not None
    }


def query_status(session: zenoh.Session, keys, service: str, timeout: float = 3.0) -> dict | None:
    """A service's StatusResponder answer ({"counters": {...}, ...}), or None if it did not answer."""
    import msgpack

    for r in session.get(keys.status(service), timeout=timeout):
        if r.ok is not None:
            return msgpack.unpackb(r.ok.payload.to_bytes())
    return None
