#!/usr/bin/env python3
"""Benchmarks of the multi-process stack (issue: five-process real-time stack).

Run from the repository root after `cargo build --release`:

    python3 benches/stack.py [--pairs 3] [--seconds 10] [--long 60]

1. End-to-end latency of the stack at 1 kHz against a bare iceoryx2 chain of
   five processes (`flowbound stage bare-chain`: same message size class, same
   publish + event + ppoll scheme), alternating, same SCHED_FIFO settings.
2. Loop jitter: the plant's wake-up lateness against `cyclictest -m -p80
   -i1000` (Debian's rt-tests; installed here if missing), alternating blocks.
3. A long --rt run: missed deadlines and CPU used by the whole stack.

Ratios are of medians over the pairs (p50, p99, p99.9; never of max).
"""
import argparse, json, os, re, shutil, statistics, struct, subprocess, sys, tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")


def sh(cmd, **kw):
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw)


def ensure_cyclictest():
    if shutil.which("cyclictest"):
        return True
    try:
        subprocess.run(["apt-get", "install", "-y", "-q", "rt-tests"], check=True, capture_output=True)
    except Exception:
        try:
            subprocess.run(["apt-get", "update", "-q"], check=True, capture_output=True)
            subprocess.run(["apt-get", "install", "-y", "-q", "rt-tests"], check=True, capture_output=True)
        except Exception as e:
            print(f"cannot install rt-tests: {e}", file=sys.stderr)
    return shutil.which("cyclictest") is not None


PIN = None  # CPU to pin every process to (--pin), or None


def pinned_config():
    """The default config with every stage pinned to PIN."""
    text = sh([os.path.join(BIN, "flowbound"), "print-config"]).stdout
    text = re.sub(r"^cpus = \[\].*$", f"cpus = [{PIN}, {PIN}, {PIN}, {PIN}, {PIN}]", text, flags=re.M)
    fd, path = tempfile.mkstemp(suffix=".toml", prefix="fb-bench-")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def launch(seconds, rt=True):
    out = tempfile.mkdtemp(prefix="fb-bench-")
    args = [os.path.join(BIN, "flowbound"), "launch", "--quiet", "--duration", str(seconds), "--out", out]
    if PIN is not None:
        args += ["--config", pinned_config()]
    if rt:
        args.append("--rt")
    subprocess.run(args, check=True, capture_output=True, text=True)
    with open(os.path.join(out, "report.json")) as f:
        report = json.load(f)
    shutil.rmtree(out, ignore_errors=True)
    return report


def bare_chain(seconds):
    args = [os.path.join(BIN, "flowbound"), "stage", "bare-chain", "run", "--cycles", str(int(seconds * 1000)), "--fifo", "80"]
    if PIN is not None:
        args += ["--cpu", str(PIN)]
    r = sh(args)
    m = re.search(r"end-to-end latency ns: p50 (\d+) p99 (\d+) max (\d+)", r.stdout)
    return {"p50_ns": int(m.group(1)), "p99_ns": int(m.group(2)), "max_ns": int(m.group(3))}


def cyclictest(seconds):
    r = sh(["cyclictest", "-m", "-p80", "-i1000", "-t1", "-q", "-h", "20000", "-D", f"{seconds}s"])
    counts = {}
    for line in r.stdout.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit():
            counts[int(parts[0])] = int(parts[1])
    total = sum(counts.values())

    def q(p):
        acc = 0
        for us in sorted(counts):
            acc += counts[us]
            if acc >= p * total:
                return us * 1000
        return max(counts) * 1000

    return {"p50_ns": q(0.5), "p99_ns": q(0.99), "p999_ns": q(0.999), "count": total}


def hold_cpu_dma_latency():
    """Zero idle-state latency for the whole benchmark, so the bare chain, the
    stack and cyclictest (which sets it itself) all run under the same rule.
    The stack's plant also requests it with --rt."""
    try:
        f = open("/dev/cpu_dma_latency", "wb", buffering=0)
        f.write(struct.pack("i", 0))
        return f
    except OSError as e:
        print(f"note: /dev/cpu_dma_latency not writable ({e}); idle states add latency to every run", file=sys.stderr)
        return None


def main():
    guard = hold_cpu_dma_latency()
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10)
    ap.add_argument("--long", type=float, default=60)
    ap.add_argument("--pin", type=int, default=None, help="pin every process (stack and bare chain) to this CPU")
    a = ap.parse_args()
    global PIN
    PIN = a.pin
    print(f"pinning: {'all processes on CPU %d' % PIN if PIN is not None else 'none'}")

    print(f"== 1. end-to-end latency, stack vs bare chain, {a.pairs} pairs of {a.seconds} s, SCHED_FIFO")
    ratios = []
    for i in range(a.pairs):
        b = bare_chain(a.seconds)
        s = launch(a.seconds)["histograms"]["end_to_end"]
        ratios.append(s["p99_ns"] / b["p99_ns"])
        print(f"  pair {i+1}: bare p50 {b['p50_ns']/1e3:.1f} p99 {b['p99_ns']/1e3:.1f} µs | "
              f"stack p50 {s['p50_ns']/1e3:.1f} p99 {s['p99_ns']/1e3:.1f} µs | p99 ratio {ratios[-1]:.2f}")
    print(f"  median p99 ratio stack/bare: {statistics.median(ratios):.2f} (target ≤ 1.2)")

    print(f"== 2. loop jitter, plant wake-up lateness vs cyclictest -m -p80 -i1000, {a.pairs} pairs of {a.seconds} s")
    if ensure_cyclictest():
        r50, r99, r999 = [], [], []
        for i in range(a.pairs):
            c = cyclictest(a.seconds)
            s = launch(a.seconds)["histograms"]["loop_lateness"]
            r50.append(s["p50_ns"] / max(c["p50_ns"], 1))
            r99.append(s["p99_ns"] / max(c["p99_ns"], 1))
            r999.append(s["p999_ns"] / max(c["p999_ns"], 1))
            print(f"  pair {i+1}: cyclictest p50 {c['p50_ns']/1e3:.0f} p99 {c['p99_ns']/1e3:.0f} p99.9 {c['p999_ns']/1e3:.0f} µs | "
                  f"plant p50 {s['p50_ns']/1e3:.1f} p99 {s['p99_ns']/1e3:.1f} p99.9 {s['p999_ns']/1e3:.1f} µs")
        print(f"  median ratios plant/cyclictest: p50 {statistics.median(r50):.2f}  p99 {statistics.median(r99):.2f}  "
              f"p99.9 {statistics.median(r999):.2f} (target p99 ≤ 1.25)")
    else:
        print("  cyclictest not available: skipped")

    print(f"== 3. {a.long} s at 1 kHz with --rt")
    r = launch(a.long)
    print(f"  cycles {r['cycles']}  missed deadlines {r['missed_deadlines']}  "
          f"CPU {r['cpu_percent_of_one_core']:.1f} % of one core (stages {r['stages_cpu_s']:.2f} s, launcher {r['launcher_cpu_s']:.2f} s, wall {r['wall_s']:.1f} s)")
    lat = r["histograms"]["loop_lateness"]
    e2e = r["histograms"]["end_to_end"]
    print(f"  loop lateness p50 {lat['p50_ns']/1e3:.1f} p99 {lat['p99_ns']/1e3:.1f} p99.9 {lat['p999_ns']/1e3:.1f} max {lat['max_ns']/1e3:.0f} µs; "
          f"end-to-end p50 {e2e['p50_ns']/1e3:.1f} p99 {e2e['p99_ns']/1e3:.1f} max {e2e['max_ns']/1e3:.0f} µs")
    del guard


if __name__ == "__main__":
    main()
