#!/usr/bin/env python3
"""Benchmark of the Zenoh bridge (issue 10): what bridging the stack costs.

Run from the repository root after `cargo build --release`:

    python3 benches/zenoh.py [--pairs 3] [--seconds 10] [--pin CPU]

Pairs of `flowbound launch --rt --no-record --duration S`, the order
alternating from pair to pair (off-on, on-off, …) so a drift of the host
cancels out:
  off: no bridge
  on:  `--zenoh-listen tcp/127.0.0.1:PORT` (the default topics at 50 Hz,
       status at 1 Hz) with one subscriber, `flowbound monitor`, on every
       topic of the run.
Reported per pair: the stages' end-to-end p99 (and p50) off and on, their
ratio, and the bridge's CPU (`zenoh_bridge.cpu_percent_of_one_core`: the
bridge process, Zenoh's threads included, over its wall time). Medians over
the pairs. `/dev/cpu_dma_latency` is held at 0 throughout.
"""
import argparse, json, os, shutil, statistics, subprocess, tempfile

from deployments import config  # benches/deployments.py: the default config, optionally pinned
from recording import free_port  # benches/recording.py
from stack import hold_cpu_dma_latency  # benches/stack.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLOWBOUND = os.path.join(ROOT, "target", "release", "flowbound")


def launch(seconds, cfg, bridge):
    out = tempfile.mkdtemp(prefix="fb-bench-zenoh-")
    args = [FLOWBOUND, "launch", "--quiet", "--rt", "--no-record", "--duration", str(seconds),
            "--config", cfg, "--out", os.path.join(out, "run")]
    monitor = None
    if bridge:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        args += ["--zenoh-listen", endpoint]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        monitor = subprocess.Popen([FLOWBOUND, "monitor", "--connect", endpoint, "run"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    else:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    proc.wait()
    monitor_rc = None
    if monitor is not None:
        monitor.communicate(timeout=30)
        monitor_rc = monitor.returncode
    with open(os.path.join(out, "run", "report.json")) as f:
        r = json.load(f)
    shutil.rmtree(out, ignore_errors=True)
    e2e = r["histograms"]["end_to_end"]
    b = r.get("zenoh_bridge") or {}
    return {
        "p50_us": e2e["p50_ns"] / 1e3,
        "p99_us": e2e["p99_ns"] / 1e3,
        "missed": r["missed_deadlines"],
        "bridge_pct": b.get("cpu_percent_of_one_core", 0.0),
        "published": sum(b.get("published", {}).values()),
        "monitor_rc": monitor_rc,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--pin", type=int, default=None)
    a = ap.parse_args()
    cfg = config(a.pin)
    ratios, pcts = [], []
    with hold_cpu_dma_latency():
        for k in range(a.pairs):
            if k % 2 == 0:
                off = launch(a.seconds, cfg, False)
                on = launch(a.seconds, cfg, True)
            else:
                on = launch(a.seconds, cfg, True)
                off = launch(a.seconds, cfg, False)
            ratio = on["p99_us"] / off["p99_us"]
            ratios.append(ratio)
            pcts.append(on["bridge_pct"])
            print(f"pair {k + 1}: e2e p50/p99 off {off['p50_us']:.0f}/{off['p99_us']:.0f} µs, "
                  f"on {on['p50_us']:.0f}/{on['p99_us']:.0f} µs, p99 on/off {ratio:.3f}; "
                  f"missed off {off['missed']} on {on['missed']}; bridge CPU {on['bridge_pct']:.2f} % "
                  f"({on['published']} messages published; monitor exit {on['monitor_rc']})", flush=True)
    os.remove(cfg)
    print(f"median p99 on/off {statistics.median(ratios):.3f} (target within ±5 %); "
          f"bridge CPU {statistics.median(pcts):.2f} % of one core (target ≤ 5 %)")


if __name__ == "__main__":
    main()
