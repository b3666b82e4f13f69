"""A Zenoh client run inside a namespace for a test: tries a TLS identity, listens, publishes.

Tests live outside the namespaces, so what a laptop or an intruder would do there is done by
this program (``ip netns exec NS python -m tests.runtime.deploy.probe ...``), which prints one JSON line.

    probe connect ENDPOINT [--tls-dir D --name N]          can this identity open a session?
    probe laptop ENDPOINT --tls-dir D --namespace NS --put KEY ...   subscribe to all, publish some
    probe listen ENDPOINT --seconds S --key KEY ... [--until KEY]   what arrives on these keys (for S,
                                                              or until a mark on the --until key)
    probe stats ENDPOINT --namespace NS                       message counts of every operator, until killed
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time

import zenoh

from runtime import codec, keys, zenohcfg
from runtime.messages import Count, Stats

MARK = 424242  # the value a probe publishes, so a listener can tell it from real traffic


def _config(endpoint: str, tls_dir: str | None, name: str | None) -> zenoh.Config:
    values = {
        "mode": "client",
        "connect/endpoints": [endpoint],
        "connect/timeout_ms": 2000,
        "scouting/multicast/enabled": False,
    }
    if tls_dir:
        tls = {"root_ca_certificate": f"{tls_dir}/ca.pem"}
        if name:
            tls.update(
                connect_certificate=f"{tls_dir}/{name}.pem",
                connect_private_key=f"{tls_dir}/{name}.key",
                enable_mtls=True,
            )
        values["transport/link/tls"] = tls
    cfg = zenoh.Config()
    for path, value in values.items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


def connect(args: argparse.Namespace) -> dict:
    try:
        session = zenoh.open(_config(args.endpoint, args.tls_dir, args.name))
    except zenoh.ZError as exc:
        return {"connected": False, "error": str(exc).splitlines()[0][:200]}
    session.close()
    return {"connected": True}


def laptop(args: argparse.Namespace) -> dict:
    session = zenoh.open(_config(args.endpoint, args.tls_dir, args.name))
    seen: dict[str, int] = {}
    sub = session.declare_subscriber(
        f"{keys.ROOT}/{args.namespace}/**",
        lambda s: seen.__setitem__(str(s.key_expr), seen.get(str(s.key_expr), 0) + 1),
    )
    time.sleep(args.seconds)
    for key in args.put:
        session.put(key, codec.encode(Count(value=MARK)), congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)  # let the puts leave before the session closes
    sub.undeclare()
    session.close()
    return {"seen": seen}


def listen(args: argparse.Namespace) -> dict:
    session = zenoh.open(zenohcfg.client([args.endpoint]))
    marks: dict[str, int] = {}
    heard_last = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes())
        except codec.MessageError:
            return
        if getattr(msg, "value", None) == MARK:
            key = str(sample.key_expr)
            marks[key] = marks.get(key, 0) + 1
            if key == args.until:  # one session's puts keep their order: what it put before is here too
                heard_last.set()

    subs = [session.declare_subscriber(k, on_sample) for k in args.keys]
    print(json.dumps({"listening": True}), flush=True)
    heard_last.wait(args.seconds)
    for s in subs:
        s.undeclare()
    session.close()
    return {"marks": marks}


def stats(args: argparse.Namespace) -> dict:
    """Print every operator's message counts as they are reported, one JSON line each, until killed."""
    session = zenoh.open(zenohcfg.client([args.endpoint]))

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            s = codec.decode(sample.payload.to_bytes(), Stats)
        except codec.MessageError:
            return
        print(
            json.dumps(
                {
                    "op": s.operator,
                    "pid": s.pid,
                    "inputs": {p: v.messages for p, v in s.inputs.items()},
                    "outputs": {p: v.messages for p, v in s.outputs.items()},
                }
            ),
            flush=True,
        )

    session.declare_subscriber(keys.stats(args.namespace), on_sample)
    print(json.dumps({"listening": True}), flush=True)
    signal.sigwait([signal.SIGTERM, signal.SIGINT])
    session.close()
    return {"stopped": True}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("connect", "laptop", "listen", "stats"):
        q = sub.add_parser(name)
        q.add_argument("endpoint")
        q.add_argument("--tls-dir")
        q.add_argument("--name", help="certificate name in --tls-dir (none: no client certificate)")
        q.add_argument("--namespace", default="*")
        q.add_argument("--seconds", type=float, default=2.0)
        q.add_argument("--put", action="append", default=[], metavar="KEY")
        q.add_argument("--key", action="append", default=[], dest="keys", help="key to listen to")
        q.add_argument("--until", help="listen: stop at the first mark on this key (--seconds: at the latest)")
    args = p.parse_args(argv)
    if args.command == "stats":
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGTERM, signal.SIGINT])  # for sigwait
    result = {"connect": connect, "laptop": laptop, "listen": listen, "stats": stats}[args.command](args)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)  # Zenoh's threads can keep a finished interpreter from exiting
