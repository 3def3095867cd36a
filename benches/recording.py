#!/usr/bin/env python3
"""Benchmark of the recorder (issue 8): what recording and a live viewer cost.

Run from the repository root after `cargo build --release --workspace --all-targets`
(the viewer is `target/release/examples/viewer`):

    python3 benches/recording.py [--pairs 3] [--seconds 10] [--pin CPU]

Alternating pairs of `flowbound launch --rt --duration S`:
  off: `--no-record` (trace.csv only; no run.mcap, no live server)
  on:  run.mcap + `--live` with one viewer subscribed to every channel
       (`examples/viewer`), reading as fast as it can.
Reported per pair: the stages' end-to-end p99 (and p50) off and on, their
ratio, and the recorder's CPU (`recorder_cpu_percent_of_one_core`: the drain
loop plus every sink thread and the live server's threads, over wall time).
Medians over the pairs. `/dev/cpu_dma_latency` is held at 0 throughout.
"""
import argparse, json, os, shutil, socket, statistics, subprocess, tempfile

from deployments import config  # benches/deployments.py: the default config, optionally pinned
from stack import hold_cpu_dma_latency  # benches/stack.py, beside this script

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def launch(seconds, cfg, recording):
    out = tempfile.mkdtemp(prefix="fb-bench-rec-")
    args = [os.path.join(BIN, "flowbound"), "launch", "--quiet", "--rt", "--duration", str(seconds),
            "--config", cfg, "--out", out]
    viewer = None
    if recording:
        port = free_port()
        args += ["--live", f"127.0.0.1:{port}"]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        viewer = subprocess.Popen([os.path.join(BIN, "examples", "viewer"), f"127.0.0.1:{port}"],
                                  stdout=subprocess.PIPE, text=True)
    else:
        args += ["--no-record"]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    proc.wait()
    received = 0
    if viewer is not None:
        text = viewer.communicate(timeout=30)[0]
        received = sum(int(l.split()[1]) for l in text.splitlines() if l.strip())
    with open(os.path.join(out, "report.json")) as f:
        r = json.load(f)
    shutil.rmtree(out, ignore_errors=True)
    e2e = r["histograms"]["end_to_end"]
    return {
        "p50_us": e2e["p50_ns"] / 1e3,
        "p99_us": e2e["p99_ns"] / 1e3,
        "missed": r["missed_deadlines"],
        "recorder_pct": r["recorder_cpu_percent_of_one_core"],
        "recorder_cpu_s": r["recorder_cpu_s"],
        "dropped": r["recorder_dropped"],
        "viewer_received": received,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--pin", type=int, default=None)
    a = ap.parse_args()
    cfg = config(a.pin)
    ratios, pct_on, pct_off = [], [], []
    with hold_cpu_dma_latency():
        for k in range(a.pairs):
            off = launch(a.seconds, cfg, False)
            on = launch(a.seconds, cfg, True)
            ratio = on["p99_us"] / off["p99_us"]
            ratios.append(ratio)
            pct_on.append(on["recorder_pct"])
            pct_off.append(off["recorder_pct"])
            print(f"pair {k + 1}: e2e p50/p99 off {off['p50_us']:.0f}/{off['p99_us']:.0f} µs, "
                  f"on {on['p50_us']:.0f}/{on['p99_us']:.0f} µs, p99 on/off {ratio:.3f}; "
                  f"missed off {off['missed']} on {on['missed']}; recorder CPU off {off['recorder_pct']:.2f} % "
                  f"on {on['recorder_pct']:.2f} % {json.dumps({s: round(v, 3) for s, v in on['recorder_cpu_s'].items()})}; "
                  f"viewer received {on['viewer_received']}; dropped {on['dropped']}", flush=True)
    os.remove(cfg)
    print(f"median p99 on/off {statistics.median(ratios):.3f} (target ≤ 1.05); "
          f"recorder CPU with MCAP + live + 1 viewer {statistics.median(pct_on):.2f} % of one core "
          f"(target ≤ 5 %), trace only {statistics.median(pct_off):.2f} %")


if __name__ == "__main__":
    main()
