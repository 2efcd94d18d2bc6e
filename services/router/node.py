"""`odomlearn router`: a zenoh session in router mode, kept open until SIGINT/SIGTERM.

A router without authentication lets every client that reaches it publish anything, serve any key
and declare any token. On loopback only the machine's own processes reach it; beyond loopback (an
address of a network interface, 0.0.0.0, a host name) it refuses to start unless its config
authenticates clients (usrpwd with a dictionary, as deploy/zenoh-router-secure.json5, or mutual TLS),
or --allow-unauthenticated says the network is trusted (docs/reliability.md says what that leaves open).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import sys
import time

import zenoh

from odomlearn.common.runtime import cli, zconf
from odomlearn.common.runtime.lifecycle import run_node

log = logging.getLogger("odomlearn.router")
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")


class Router:
    """Nothing to do but exist: the session routes; run_node keeps it open."""

    def __init__(self, session: zenoh.Session, listen: str) -> None:
        log.info("router %s listening on %s", session.zid(), listen)

    def spin_once(self) -> None:
        time.sleep(0.2)  # idle; run_node checks for SIGINT/SIGTERM between spins

    def close(self) -> None:
        log.info("router stopped")


def _json(conf: zenoh.Config, key: str):
    value = conf.get_json(key)
    return json.loads(value) if isinstance(value, str) else value


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a router config listens on (a plain list, or the per-mode map of Zenoh's default)."""
    value = _json(conf, "listen/endpoints")
    if isinstance(value, dict):
        value = value.get("router", [])
    return [str(e) for e in value or []]


def is_loopback(endpoint: str) -> bool:
    """tcp/127.0.0.1:7447, tls/localhost:7447, tcp/[::1]:7447, a unix socket: only this machine reaches it."""
    proto, _, address = endpoint.partition("/")
    if proto in LOCAL_PROTOCOLS:
        return True
    host = address.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # another host name: it resolves to a network interface
        return False


def authenticates(conf: zenoh.Config) -> bool:
    """Whether the router makes clients prove who they are (usrpwd with a dictionary, or mutual TLS)."""
    usrpwd = _json(conf, "transport/auth/usrpwd") or {}
    tls = _json(conf, "transport/link/tls") or {}
    return bool(usrpwd.get("dictionary_file")) or bool(tls.get("enable_mtls"))


def build_parser() -> argparse.ArgumentParser:
    p = cli.parser(
        "odomlearn router", "Run a Zenoh router (listens on tcp/127.0.0.1:7447 by default).", default_mode="router"
    )
    p.add_argument(
        "--allow-unauthenticated",
        action="store_true",
        help="listen beyond loopback without authentication (any client that reaches it may publish samples, "
        "weights and odometry; only on a network that is yours, with a stream key in every service)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    conf = zconf.make_config(args)
    listen = listen_endpoints(conf)
    exposed = [e for e in listen if not is_loopback(e)]
    if exposed and not authenticates(conf) and not args.allow_unauthenticated:
        print(
            f"odomlearn router: error: {', '.join(exposed)} is reachable from other machines and this router "
            "does not authenticate clients: use --config deploy/zenoh-router-secure.json5 (or mutual TLS; "
            "docs/deploy.md), or --allow-unauthenticated on a network that is yours",
            file=sys.stderr,
        )
        return 2
    if exposed and not authenticates(conf):
        log.warning("listening on %s without authentication (--allow-unauthenticated)", ", ".join(exposed))
    return run_node(args, lambda session: Router(session, json.dumps(listen)))
