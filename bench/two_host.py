"""Bench: ControlState and UsFrame latency across a veth link between two network namespaces.

The two-machine set-up of ``deploy/`` without the rig: an "imaging" and a "control" namespace
joined by a veth pair (a /30 in 10.231.x.x that exists only inside them), the deploy/ Zenoh
configs (peer, shared memory off, 1 s lease) with fresh certificates from
``deploy/make-certs.sh``, once with TLS + mutual authentication + the access-control list as
shipped, once with the same configs on plain TCP and no ACL. Directions as in the system:
ControlState (≈0.5 KB, express, 50 Hz) from the control namespace to the imaging namespace;
a 640×480 uint8 UsFrame (≈300 KB, 30 Hz) from the imaging namespace to a consumer on the
control PC (an operator's viewer). Each message is stamped at ``put`` (``stamp_ns``, before
encoding); the receiver subtracts it from its clock after decoding. Both namespaces share the
kernel's clock, so this is the one-way latency: encode, TLS, veth, decode, Python callback.

Needs root (``ip netns``); elsewhere it prints why and writes nothing.

    sudo python -m bench.two_host [--states 500] [--frames 150]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import bench_frame, bench_state, report
from shared_schema import messages as m
from shared_schema.codec import decode, encode

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
BENCH_RIG = "bench"
PORT = 7447
STATE_HZ = 50.0
FRAME_HZ = 30.0
FRAME_SHAPE = (480, 640)
WARMUP = 20
SETTLE_S = 2.0
ROLE_TIMEOUT_S = 300.0
NS_TO_MS = 1e-6


# ---------------------------------------------------------------------------- messages

def _message(kind: str, i: int, image: np.ndarray[Any, np.dtype[np.uint8]]) -> m.ControlState | m.UsFrame:
    """Message number ``i`` of ``kind`` (``state`` or ``frame``) on the bench rig."""
    return bench_state(i, BENCH_RIG) if kind == "state" else bench_frame(i, image, BENCH_RIG)


KINDS: dict[str, tuple[str, type[m.Message], float]] = {
    "state": (f"sarco/{BENCH_RIG}/control/state", m.ControlState, STATE_HZ),
    "frame": (f"sarco/{BENCH_RIG}/imaging/us/frame", m.UsFrame, FRAME_HZ),
}


# ---------------------------------------------------------------------------- the two roles

def _open(config: str, listen: list[str], connect: list[str], tls: bool) -> Any:
    import zenoh

    text = Path(config).read_text(encoding="utf-8")
    conf = zenoh.Config.from_json5(text)
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    if not tls:  # plain TCP: no certificate, so no CN for the ACL to match
        conf.insert_json5("access_control/enabled", "false")
    return zenoh.open(conf)


def run_sub(args: argparse.Namespace) -> dict[str, Any]:
    """Receive ``args.count`` messages after the warm-up; one-way latencies (ms) and losses."""
    key, cls, _ = KINDS[args.kind]
    lat_ms: list[float] = []
    seen: set[int] = set()
    done = threading.Event()

    def on_sample(sample: Any) -> None:
        msg = decode(sample.payload.to_bytes(), cls)
        now = time.time_ns()
        if msg.seq < WARMUP:
            return
        seen.add(msg.seq)
        lat_ms.append((now - msg.stamp_ns) * NS_TO_MS)
        if len(seen) >= args.count:
            done.set()

    session = _open(args.config, [args.endpoint], [], args.tls)
    try:
        sub = session.declare_subscriber(key, on_sample)
        print("ready", file=sys.stderr, flush=True)
        done.wait(timeout=ROLE_TIMEOUT_S)
        sub.undeclare()
        links = [str(link.auth_identifier) for link in session.info.links()]
    finally:
        session.close()
    return {"latencies_ms": lat_ms, "received": len(seen), "links": links}


def run_pub(args: argparse.Namespace) -> dict[str, Any]:
    """Publish warm-up + ``args.count`` messages at the kind's rate."""
    from shared_schema.node import TypedPublisher

    key, _, rate_hz = KINDS[args.kind]
    session = _open(args.config, [], [args.endpoint], args.tls)
    try:
        time.sleep(SETTLE_S)
        pub = TypedPublisher(session, key, express=args.kind == "state")
        image = np.random.default_rng(0).integers(0, 255, FRAME_SHAPE, dtype=np.uint8)
        period_s = 1.0 / rate_hz
        next_t = time.monotonic()
        for i in range(WARMUP + args.count + args.count // 10):  # a few extra in case the tail is lost
            pub.put(_message(args.kind, i, image))
            next_t += period_s
            time.sleep(max(0.0, next_t - time.monotonic()))
        pub.undeclare()
    finally:
        session.close()
    return {"sent": WARMUP + args.count}


# ---------------------------------------------------------------------------- the lab

def _ip(*args: str) -> None:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip()}")


class _Lab:
    """Two namespaces joined by a veth pair; ``close()`` deletes them (and the pair)."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}{secrets.token_hex(2)}"
        third = 1 + secrets.randbelow(250)
        self.ns = {"imaging": f"sarco-bimg-{tag}", "control": f"sarco-bctl-{tag}"}
        self.veth = {"imaging": f"sbi{tag}", "control": f"sbc{tag}"}
        self.addr = {"imaging": f"10.231.{third}.1", "control": f"10.231.{third}.2"}
        self._made: list[str] = []
        try:
            for side in ("imaging", "control"):
                _ip("netns", "add", self.ns[side])
                self._made.append(self.ns[side])
            _ip("link", "add", self.veth["imaging"], "netns", self.ns["imaging"], "type", "veth",
                "peer", "name", self.veth["control"], "netns", self.ns["control"])
            for side in ("imaging", "control"):
                _ip("-n", self.ns[side], "addr", "add", f"{self.addr[side]}/30", "dev", self.veth[side])
                _ip("-n", self.ns[side], "link", "set", self.veth[side], "up")
                _ip("-n", self.ns[side], "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        while self._made:
            subprocess.run(["ip", "netns", "del", self._made.pop()], capture_output=True, timeout=20)


def _configs(tmp: Path, lab: _Lab) -> dict[str, Path]:
    tls = tmp / "tls"
    script = str(DEPLOY / "make-certs.sh")
    for step in (["ca"], ["host", "imaging-host", lab.addr["imaging"]], ["host", "control-host", lab.addr["control"]]):
        subprocess.run(["bash", script, "-d", str(tls), *step], check=True, capture_output=True, timeout=60)
    out = {}
    for name in ("imaging-host", "control-host"):
        text = (DEPLOY / "zenoh" / f"{name}.json5").read_text(encoding="utf-8")
        text = (text.replace("/etc/sarcoscan/tls/", f"{tls}/").replace("192.168.50.1", lab.addr["imaging"])
                .replace("192.168.50.2", lab.addr["control"]))
        out[name] = tmp / f"{name}.json5"
        out[name].write_text(text, encoding="utf-8")
    return out


def _role(lab: _Lab, side: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(["ip", "netns", "exec", lab.ns[side], sys.executable, "-m", "bench.two_host", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            start_new_session=True)


def _end(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, 9)
        proc.wait()


def _measure(lab: _Lab, configs: dict[str, Path], kind: str, count: int, tls: bool) -> dict[str, Any]:
    """One run: the subscriber listens in one namespace, the publisher connects from the other."""
    pub_side, sub_side = ("control", "imaging") if kind == "state" else ("imaging", "control")
    scheme = "tls" if tls else "tcp"
    endpoint = f"{scheme}/{lab.addr[sub_side]}:{PORT}"
    common = ["--kind", kind, "--count", str(count)] + (["--tls"] if tls else [])
    sub = _role(lab, sub_side, "--role", "sub", "--config", str(configs[f"{sub_side}-host"]),
                "--endpoint", endpoint, *common)
    pub = None
    try:
        assert sub.stderr is not None
        while "ready" not in sub.stderr.readline():
            if sub.poll() is not None:
                raise RuntimeError(f"the subscriber exited: {sub.stderr.read()[-2000:]}")
        pub = _role(lab, pub_side, "--role", "pub", "--config", str(configs[f"{pub_side}-host"]),
                    "--endpoint", endpoint, *common)
        out, err = sub.communicate(timeout=ROLE_TIMEOUT_S)
        if sub.returncode != 0:
            raise RuntimeError(f"the subscriber failed: {err[-2000:]}")
        pub.communicate(timeout=ROLE_TIMEOUT_S)
        result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
        return result
    finally:
        _end(sub)
        if pub is not None:
            _end(pub)


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--states", type=int, default=500, help="ControlStates measured per run (default 500)")
    p.add_argument("--frames", type=int, default=150, help="UsFrames measured per run (default 150)")
    p.add_argument("--role", choices=["sub", "pub"], help=argparse.SUPPRESS)
    p.add_argument("--kind", choices=list(KINDS), help=argparse.SUPPRESS)
    p.add_argument("--count", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--config", help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    p.add_argument("--tls", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role is not None:
        result = run_sub(args) if args.role == "sub" else run_pub(args)
        print(json.dumps(result))
        return 0
    if os.geteuid() != 0 or shutil.which("ip") is None:
        print("bench.two_host: skipped — network namespaces need root and iproute2", file=sys.stderr)
        return 0
    lab = _Lab()
    rows: list[list[Any]] = []
    try:
        with tempfile.TemporaryDirectory(prefix="sarco-bench-2host-") as tmp:
            configs = _configs(Path(tmp), lab)
            for tls in (True, False):
                for kind, count in (("state", args.states), ("frame", args.frames)):
                    r = _measure(lab, configs, kind, count, tls)
                    lat = r["latencies_ms"]
                    rows.append([kind, "TLS+mTLS+ACL" if tls else "TCP",
                                 len(encode(_message(kind, 0, np.zeros(FRAME_SHAPE, np.uint8)))),
                        count, r["received"], round(statistics.median(lat), 3) if lat else None,
                        round(_pct(lat, 90), 3), round(_pct(lat, 99), 3), round(max(lat), 3) if lat else None])
    finally:
        lab.close()
    report("two_host", ["message", "link", "bytes", "sent", "received", "p50_ms", "p90_ms", "p99_ms", "max_ms"],
           rows, extra={"link": "veth pair between two network namespaces", "shared_memory": False,
                        "state_hz": STATE_HZ, "frame_hz": FRAME_HZ,
                        "latency": "one-way: put (stamp_ns) → decoded in the subscriber's callback, one clock"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
