#!/usr/bin/env python3
"""Benchmarks of the three deployments of the same stage code (framework issue).

Run from the repository root after `cargo build --release`:

    python3 benches/deployments.py [--pairs 3] [--seconds 10] [--pin CPU]

1. processes at 1 kHz: end-to-end p99 against the bare five-process iceoryx2
   chain (`flowbound stage bare-chain`), same SCHED_FIFO and pinning, alternating.
2. threads vs processes at 1 kHz: end-to-end p50, alternating.
3. lockstep at 10 kHz: end-to-end (sensor frame to valve command) p99, and
   missed deadlines against `cyclictest -m -p80 -i100` wake-ups later than
   80 µs in the same window (alternating blocks of the same length).

Every ratio is a median over the pairs of per-pair ratios of medians or
percentiles (never of maxima). `/dev/cpu_dma_latency` is held at 0 for the
whole script, so both sides of every comparison run under the same rule.
Zero allocation per cycle in every deployment is a test
(`tests/launch.rs`), not a benchmark.
"""
import argparse, json, os, re, shutil, statistics, subprocess, sys, tempfile

from stack import hold_cpu_dma_latency  # benches/stack.py, beside this script

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")


def sh(cmd):
    return subprocess.run(cmd, check=True, capture_output=True, text=True)


def config(pin=None, rate_hz=None):
    text = sh([os.path.join(BIN, "flowbound"), "print-config"]).stdout
    if pin is not None:
        text = re.sub(r"^cpus = \[\].*$", f"cpus = [{pin}, {pin}, {pin}, {pin}, {pin}]", text, flags=re.M)
    if rate_hz is not None:
        text = re.sub(r"^rate_hz = [0-9.]+", f"rate_hz = {rate_hz:.1f}", text, flags=re.M)
    fd, path = tempfile.mkstemp(suffix=".toml", prefix="fb-bench-")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def launch(deployment, seconds, pin=None, rate_hz=None):
    out = tempfile.mkdtemp(prefix="fb-bench-")
    cfg = config(pin, rate_hz)
    args = [os.path.join(BIN, "flowbound"), "launch", "--quiet", "--rt", "--duration", str(seconds),
            "--deployment", deployment, "--config", cfg, "--out", out]
    subprocess.run(args, check=True, capture_output=True, text=True)
    with open(os.path.join(out, "report.json")) as f:
        report = json.load(f)
    shutil.rmtree(out, ignore_errors=True)
    os.remove(cfg)
    return report


def bare_chain(seconds, pin=None):
    args = [os.path.join(BIN, "flowbound"), "stage", "bare-chain", "run", "--cycles", str(int(seconds * 1000)), "--fifo", "80"]
    if pin is not None:
        args += ["--cpu", str(pin)]
    m = re.search(r"end-to-end latency ns: p50 (\d+) p99 (\d+) max (\d+)", sh(args).stdout)
    return {"p50_ns": int(m.group(1)), "p99_ns": int(m.group(2)), "max_ns": int(m.group(3))}


def cyclictest_start(seconds, interval_us, cpu=None):
    """Starts cyclictest for `seconds` (on `cpu` if given); read it with cyclictest_late."""
    args = ["cyclictest", "-m", "-p80", f"-i{interval_us}", "-t1", "-q", "-h", "2000", "-D", f"{int(seconds)}s"]
    if cpu is not None:
        args.insert(1, f"-a{cpu}")
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def cyclictest_late(proc, late_us):
    """Wake-ups later than `late_us` in a cyclictest run started by cyclictest_start."""
    stdout, _ = proc.communicate()
    late, total, overflows = 0, 0, 0
    for line in stdout.splitlines():
        if line.startswith("# Histogram Overflows"):
            overflows = int(line.split(":")[1].split()[0])
            continue
        if line.startswith("#") or not line.strip():
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit():
            us, n = int(parts[0]), int(parts[1])
            total += n
            if us > late_us:
                late += n
    return late + overflows, total + overflows


def us(ns):
    return f"{ns / 1e3:.1f}"


def main():
    guard = hold_cpu_dma_latency()
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10)
    ap.add_argument("--pin", type=int, default=None, help="pin every process (stack and bare chain) to this CPU")
    ap.add_argument("--only", choices=["1", "2", "3"], default=None)
    a = ap.parse_args()
    pin = a.pin
    print(f"pinning: {'all on CPU %d' % pin if pin is not None else 'none'}; {a.pairs} pairs of {a.seconds} s")

    if a.only in (None, "1"):
        print("== 1. processes vs bare five-process chain, 1 kHz, end-to-end")
        ratios = []
        for i in range(a.pairs):
            b = bare_chain(a.seconds, pin)
            s = launch("processes", a.seconds, pin)["histograms"]["end_to_end"]
            ratios.append(s["p99_ns"] / b["p99_ns"])
            print(f"  pair {i+1}: bare p50 {us(b['p50_ns'])} p99 {us(b['p99_ns'])} µs | "
                  f"processes p50 {us(s['p50_ns'])} p99 {us(s['p99_ns'])} µs | p99 ratio {ratios[-1]:.2f}")
        print(f"  median p99 ratio processes/bare: {statistics.median(ratios):.2f} (issue 33: ≤ 1.2)")

    if a.only in (None, "2"):
        print("== 2. threads vs processes, 1 kHz, end-to-end")
        ratios = []
        for i in range(a.pairs):
            p = launch("processes", a.seconds, pin)["histograms"]["end_to_end"]
            t = launch("threads", a.seconds, pin)["histograms"]["end_to_end"]
            ratios.append(t["p50_ns"] / p["p50_ns"])
            print(f"  pair {i+1}: processes p50 {us(p['p50_ns'])} p99 {us(p['p99_ns'])} µs | "
                  f"threads p50 {us(t['p50_ns'])} p99 {us(t['p99_ns'])} µs | p50 ratio {ratios[-1]:.2f}")
        print(f"  median p50 ratio threads/processes: {statistics.median(ratios):.2f} (target ≤ 0.5)")

    if a.only in (None, "3") and shutil.which("cyclictest"):
        # The same window: cyclictest runs while the lockstep thread runs, on
        # the other CPU when the stack is pinned (else wherever it lands).
        other = None if pin is None else (0 if pin != 0 else 1)
        print("== 3. lockstep at 10 kHz vs cyclictest -i100 (wake-ups > 80 µs) running in the same window"
              + ("" if other is None else f" on CPU {other}"))
        p99s, ratios = [], []
        for i in range(a.pairs):
            ct = cyclictest_start(a.seconds + 1, 100, other)
            r = launch("lockstep", a.seconds, pin, rate_hz=10000.0)
            late, total = cyclictest_late(ct, 80)
            e2e = r["histograms"]["end_to_end"]
            lat = r["histograms"]["loop_lateness"]
            missed = r["missed_deadlines"]
            p99s.append(e2e["p99_ns"])
            print(f"  pair {i+1}: cyclictest {late} of {total} wake-ups > 80 µs | lockstep {r['cycles']} cycles, "
                  f"missed {missed}, skipped periods {r['skipped_periods']}, e2e p50 {us(e2e['p50_ns'])} "
                  f"p99 {us(e2e['p99_ns'])} µs, lateness p99 {us(lat['p99_ns'])} µs")
            ratios.append((missed, late))
        print(f"  median lockstep e2e p99: {us(statistics.median(p99s))} µs (target ≤ 20 µs); "
              f"missed vs late wake-ups per pair: {ratios} (target: missed ≤ late)")
    del guard


if __name__ == "__main__":
    main()
