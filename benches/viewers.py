#!/usr/bin/env python3
"""Viewers that come and go (issue 19, item 7): what they cost the loop.

Run from the repository root, as root, after `cargo build --release`:

    python3 benches/viewers.py [--pairs 3] [--seconds 10] [--viewers 50]

Alternating pairs of `flowbound launch --rt --live 127.0.0.1:PORT --duration
S` (processes deployment): in one run nobody connects; in the other, VIEWERS
Foxglove WebSocket clients connect one after the other over the run, each
offering the `foxglove.websocket.v1` subprotocol, reading the server's
advertisement, subscribing to `/boom` and `/flow_diagnostics`, reading three
messages and closing. The client is a plain socket speaking the WebSocket
handshake and frames (no library), so the bench needs nothing installed.
Per run: missed deadlines and the end-to-end p99; and, for the launcher,
its open fds and threads before the first viewer and after the last.
Medians over the pairs.
"""
import argparse, base64, json, os, shutil, socket, statistics, struct, subprocess, tempfile, threading, time

from recording import free_port  # benches/recording.py
from stack import hold_cpu_dma_latency  # benches/stack.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "flowbound")


class Conn:
    """A socket with the bytes read past what was asked kept for later."""

    def __init__(self, sock):
        self.sock, self.buf = sock, b""

    def exact(self, n):
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def until(self, marker):
        while marker not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        i = self.buf.index(marker) + len(marker)
        out, self.buf = self.buf[:i], self.buf[i:]
        return out


def read_frame(conn):
    """(opcode, payload) of the next WebSocket frame from the server."""
    h = conn.exact(2)
    op, n = h[0] & 0x0F, h[1] & 0x7F
    if n == 126:
        n = struct.unpack(">H", conn.exact(2))[0]
    elif n == 127:
        n = struct.unpack(">Q", conn.exact(8))[0]
    return op, conn.exact(n)


def send_text(sock, text):
    data = text.encode()
    mask = os.urandom(4)
    head = bytes([0x81])
    n = len(data)
    head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
    sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))


def visit(port):
    """One viewer: connect, subscribe, read three messages, close."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                  "Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n").encode())
    conn = Conn(sock)
    resp = conn.until(b"\r\n\r\n")
    if b" 101 " not in resp.split(b"\r\n")[0]:
        raise ConnectionError(resp.split(b"\r\n")[0].decode())
    channels = {}
    while not channels:
        op, payload = read_frame(conn)
        if op == 1:
            msg = json.loads(payload)
            if msg.get("op") == "advertise":
                channels = {c["topic"]: c["id"] for c in msg["channels"]}
    subs = [{"id": i, "channelId": channels[t]} for i, t in enumerate(["/boom", "/flow_diagnostics"]) if t in channels]
    send_text(sock, json.dumps({"op": "subscribe", "subscriptions": subs}))
    got = 0
    while got < 3:
        op, _ = read_frame(conn)
        got += op == 2
    sock.sendall(bytes([0x88, 0x80]) + os.urandom(4))  # close, masked, no payload
    sock.close()


def fds_threads(pid):
    return len(os.listdir(f"/proc/{pid}/fd")), len(os.listdir(f"/proc/{pid}/task"))


def run(seconds, viewers):
    out = tempfile.mkdtemp(prefix="fb-viewers-")
    port = free_port()
    p = subprocess.Popen([BIN, "launch", "--quiet", "--rt", "--duration", str(seconds), "--live", f"127.0.0.1:{port}",
                          "--out", out], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    before = after = None
    visited = 0
    if viewers:
        # Wait for the server, then spread the visits over the run.
        for _ in range(200):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.05)
        time.sleep(1.0)
        before = fds_threads(p.pid)
        # The visits take about half the run, spread over it.
        t_end = time.monotonic() + (seconds - 3.0) / 2
        for k in range(viewers):
            try:
                visit(port)
                visited += 1
            except (OSError, ConnectionError):
                pass
            left = (t_end - time.monotonic()) / max(1, viewers - k - 1)
            time.sleep(max(0.0, left))
        time.sleep(0.5)
        # The server notices a close within its next write; taken while the
        # run still goes on.
        after = fds_threads(p.pid) if p.poll() is None else None
    p.wait()
    with open(os.path.join(out, "report.json")) as f:
        r = json.load(f)
    shutil.rmtree(out, ignore_errors=True)
    return {"missed": r["missed_deadlines"], "p99": r["histograms"]["end_to_end"]["p99_ns"] / 1e3,
            "before": before, "after": after, "visited": visited}


def main():
    guard = hold_cpu_dma_latency()
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10)
    ap.add_argument("--viewers", type=int, default=50)
    a = ap.parse_args()
    quiet, busy = [], []
    for i in range(a.pairs):
        order = [0, a.viewers] if i % 2 == 0 else [a.viewers, 0]
        for n in order:
            r = run(a.seconds, n)
            (busy if n else quiet).append(r)
            extra = f", {r['visited']} viewers came and went; launcher fds/threads {r['before']} → {r['after']}" if n else ""
            print(f"pair {i + 1} viewers {n:3d}: missed {r['missed']:4d}, e2e p99 {r['p99']:.0f} µs{extra}", flush=True)
    med = lambda rs, k: statistics.median(x[k] for x in rs)
    print(f"median no viewers: missed {med(quiet, 'missed'):g}, p99 {med(quiet, 'p99'):.0f} µs")
    print(f"median {a.viewers} viewers: missed {med(busy, 'missed'):g}, p99 {med(busy, 'p99'):.0f} µs")
    ratios = [b["p99"] / q["p99"] for q, b in zip(quiet, busy)]
    print(f"p99 viewers / none per pair: {', '.join(f'{x:.2f}' for x in ratios)}; median {statistics.median(ratios):.2f}")
    del guard


if __name__ == "__main__":
    main()
