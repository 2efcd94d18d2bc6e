"""The client side: what the launcher, the operator tools, the tests, the benchmark and the services ask
of running services.

Every `get` goes through replies(): anyone on an open router may declare queryables on any key, and a
queryable that takes a query and never answers holds a plain `get` until its timeout (Zenoh's default
consolidation keeps the replies back until every queryable is done), while one declared *complete*
takes the query alone (the default target, BEST_MATCHING, then asks no one else). Asking every
queryable, keeping no reply back and stopping at the first usable one makes a flood of silent
queryables cost nothing when the real service answers (docs/reliability.md, query flood).
"""

from __future__ import annotations

from collections.abc import Iterator

import zenoh


def replies(session: zenoh.Session, selector: str, timeout: float) -> Iterator[zenoh.Sample]:
    """The ok replies of a `get` on selector, each as it arrives; error replies (a timeout) are skipped.
    Every matching queryable is asked (QueryTarget.ALL) and no reply waits for the others
    (ConsolidationMode.NONE); when the caller stops iterating, the query is cancelled."""
    token = zenoh.CancellationToken()
    try:
        for r in session.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
            cancellation_token=token,
        ):
            if r.ok is not None:
                yield r.ok
    finally:
        token.cancel()


def alive_services(session: zenoh.Session, keys, timeout: float = 1.0) -> set[str]:
    """Names of the services whose liveliness token <base>/alive/<name> is declared now."""
    return {
        str(r.ok.key_expr).rsplit("/", 1)[-1]
        for r in session.liveliness().get(keys.alive("*"), timeout=timeout)
        if r.ok is not None
    }


def query_status(session: zenoh.Session, keys, service: str, timeout: float = 3.0) -> dict | None:
    """A service's StatusResponder answer ({"counters": {...}, ...}), or None if it did not answer: the
    first reply that is a msgpack map."""
    import msgpack

    for sample in replies(session, keys.status(service), timeout):
        try:
            body = msgpack.unpackb(sample.payload.to_bytes(), raw=False, strict_map_key=False)
        except Exception:  # msgpack raises several unrelated types; a stranger's junk is not an answer
            continue
        if isinstance(body, dict):
            return body
    return None
