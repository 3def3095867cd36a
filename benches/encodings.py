#!/usr/bin/env python3
"""The recording's two encodings (issue 19): bytes and the recorder's CPU.

Run from the repository root after `cargo build --release`:

    python3 benches/encodings.py [--pairs 3] [--seconds 10]

1. At 1 kHz (the default stack, processes deployment): pairs of
   `launch --rt --duration S`, `[record] encoding = "json"` and `"protobuf"`,
   the order alternating from pair to pair. Per run: `run.mcap` bytes per
   minute of run, and the recorder's CPU (`recorder_cpu_percent_of_one_core`).
2. At 10 kHz, lockstep (`rate_hz = 10000`), the same pairs, each run beside
   `cyclictest -m -p80 -i100` for the same window: the loop's missed
   deadlines against cyclictest's wake-ups later than 90 µs, and the
   recorder's CPU.

Medians over the pairs. `/dev/cpu_dma_latency` is held at 0 throughout.
"""
import argparse, json, os, shutil, statistics, subprocess, tempfile

from deployments import cyclictest_late, cyclictest_start  # benches/deployments.py
from stack import ensure_cyclictest, hold_cpu_dma_latency  # benches/stack.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "flowbound")


def config(encoding, rate_hz=None):
    text = subprocess.run([BIN, "print-config"], check=True, capture_output=True, text=True).stdout
    text = text.replace('encoding = "protobuf"', f'encoding = "{encoding}"', 1)
    if rate_hz:
        lines = text.splitlines()
        lines = [f"rate_hz = {rate_hz:.1f}" if l.startswith("rate_hz = ") else l for l in lines]
        text = "\n".join(lines) + "\n"
    fd, path = tempfile.mkstemp(suffix=".toml", prefix="fb-enc-")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def run(encoding, seconds, deployment="processes", rate_hz=None, cyclictest=False):
    cfg = config(encoding, rate_hz)
    out = tempfile.mkdtemp(prefix="fb-enc-")
    ct = cyclictest_start(seconds, 100) if cyclictest else None
    subprocess.run([BIN, "launch", "--quiet", "--rt", "--duration", str(seconds), "--deployment", deployment,
                    "--config", cfg, "--out", out], check=True, capture_output=True)
    late = cyclictest_late(ct, 90)[0] if ct else None
    with open(os.path.join(out, "report.json")) as f:
        r = json.load(f)
    mcap = sum(os.path.getsize(os.path.join(out, e)) for e in os.listdir(out) if e.endswith(".mcap"))
    res = {
        "mb_per_min": mcap / 1e6 / (r["cycles"] * (1.0 / (rate_hz or 1000.0)) / 60.0),
        "cpu": r["recorder_cpu_percent_of_one_core"],
        "cpu_s": r["recorder_cpu_s"],
        "missed": r["missed_deadlines"],
        "cycles": r["cycles"],
        "late": late,
    }
    shutil.rmtree(out, ignore_errors=True)
    os.remove(cfg)
    return res


def main():
    guard = hold_cpu_dma_latency()
    ensure_cyclictest()  # installs Debian's rt-tests if missing
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10)
    a = ap.parse_args()
    for title, kw in [("1 kHz, processes", {}),
                      ("10 kHz, lockstep, beside cyclictest -i100", {"deployment": "lockstep", "rate_hz": 10000.0, "cyclictest": True})]:
        print(f"== {title}: {a.pairs} pairs of {a.seconds:g} s")
        got = {"json": [], "protobuf": []}
        for i in range(a.pairs):
            order = ["json", "protobuf"] if i % 2 == 0 else ["protobuf", "json"]
            for enc in order:
                r = run(enc, a.seconds, **kw)
                got[enc].append(r)
                extra = f", missed {r['missed']} vs cyclictest late {r['late']}" if r["late"] is not None else f", missed {r['missed']}"
                print(f"  pair {i + 1} {enc:8s}: {r['mb_per_min']:.1f} MB/min, recorder {r['cpu']:.1f} % "
                      f"(drain {r['cpu_s'].get('drain', 0):.2f} s, mcap {r['cpu_s'].get('mcap', 0):.2f} s, "
                      f"files {r['cpu_s'].get('files', 0):.2f} s){extra}", flush=True)
        for enc, rs in got.items():
            med = lambda k: statistics.median(x[k] for x in rs)
            line = f"  median {enc:8s}: {med('mb_per_min'):.1f} MB/min, recorder {med('cpu'):.1f} %"
            if rs[0]["late"] is not None:
                ratios = [x["missed"] / max(x["late"], 1) for x in rs]
                line += f", missed/late {statistics.median(ratios):.2f}"
            print(line)
        ratio = statistics.median(j["mb_per_min"] / p["mb_per_min"] for j, p in zip(got["json"], got["protobuf"]))
        print(f"  bytes json/protobuf (median of the pairs): {ratio:.2f}")
    del guard


if __name__ == "__main__":
    main()
