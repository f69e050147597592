"""A Zenoh router for multi-host deployments (``deploy/zenoh/router.json5``).

    python -m services.runtime.router [--zenoh-config FILE] [--listen ENDPOINT]

Runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from services.runtime.transport import TransportConfig

log = logging.getLogger(__name__)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 router configuration")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447 without --zenoh-config)")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    default = () if args.zenoh_config else ("tcp/127.0.0.1:7447",)
    tc = TransportConfig(mode="router", listen=tuple(args.listen or ()) or default, zenoh_config=args.zenoh_config)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = tc.open()
    log.info("router up, zid %s", session.zid())
    stop.wait()
    session.close()
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="darc router", description="Zenoh router for DARC")
    add_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
