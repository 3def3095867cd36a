#!/usr/bin/env python3
"""The stack under load, every deployment (issue 19, item 2).

Run from the repository root, as root, after `cargo build --release`:

    python3 benches/load.py [--pairs 2] [--seconds 8]

For each subject — `launch --rt` in the processes, threads and lockstep
deployments, the bare five-process iceoryx2 chain (`flowbound stage
bare-chain`, the reference the stack is measured against) and cyclictest
(`-m -p80 -i1000`, the machine's own floor) — three runs in a row, the
order rotating from round to round:

  none: nothing else running;
  cpu:  two `yes > /dev/null` at normal priority (one per core);
  io:   `dd` writing 64 MB blocks with fsync, in a loop, into the run's
        folder (the same disk).

Per run: missed deadlines (the bare chain: messages not back before the
next period; cyclictest: wake-ups later than 100 µs) and the end-to-end p99
(cyclictest: its latency p99). Per subject, medians over the rounds and the
ratios cpu/none and io/none, each load against the no-load runs of the same
rounds. During the io runs it also samples /proc/stat (steal, iowait, irq and
softirq time) to show where the time went.
"""
import argparse, json, os, re, shutil, statistics, subprocess, tempfile, time

from deployments import cyclictest_late, cyclictest_start  # benches/deployments.py
from stack import ensure_cyclictest, hold_cpu_dma_latency  # benches/stack.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "flowbound")


def cpu_times():
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    # user nice system idle iowait irq softirq steal
    return dict(zip(["user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal"], v))


def start_load(kind, folder):
    if kind == "cpu":
        return [subprocess.Popen(["sh", "-c", "exec yes > /dev/null"]) for _ in range(2)]
    if kind == "io":
        return [subprocess.Popen(["sh", "-c", f"while :; do dd if=/dev/zero of={folder}/hog bs=1M count=64 conv=fsync 2>/dev/null; done"])]
    return []


def stop_load(procs, folder):
    for p in procs:
        p.kill()
        p.wait()
    try:
        os.remove(os.path.join(folder, "hog"))
    except OSError:
        pass


def run_subject(subject, seconds, folder):
    """(misses, p99 µs) of one run of `subject`, writing into `folder`."""
    if subject == "bare chain":
        out = subprocess.run([BIN, "stage", "bare-chain", "run", "--cycles", str(int(seconds * 1000)), "--fifo", "80"],
                             capture_output=True, text=True, check=True).stdout
        p99 = int(re.search(r"end-to-end latency ns: p50 \d+ p99 (\d+)", out).group(1)) / 1e3
        lost = int(re.search(r"lost \(not back before the next period\): (\d+)", out).group(1))
        return lost, p99
    if subject == "cyclictest":
        ct = cyclictest_start(seconds, 1000)
        stdout, _ = ct.communicate()
        # Rebuild the histogram for the p99 and the late count.
        hist, over = [], 0
        for line in stdout.splitlines():
            if line.startswith("# Histogram Overflows"):
                over = int(line.split(":")[1].split()[0])
            elif line and line[0].isdigit():
                us, n = line.split()[:2]
                hist.append((int(us), int(n)))
        total = sum(n for _, n in hist) + over
        late = sum(n for us, n in hist if us > 100) + over
        acc, p99 = 0, float("nan")
        for us, n in hist:
            acc += n
            if acc >= 0.99 * total:
                p99 = float(us)
                break
        return late, p99
    run = os.path.join(folder, "run")
    subprocess.run([BIN, "launch", "--quiet", "--rt", "--duration", str(seconds), "--deployment", subject,
                    "--out", run], check=True, capture_output=True)
    with open(os.path.join(run, "report.json")) as f:
        r = json.load(f)
    shutil.rmtree(run, ignore_errors=True)
    return r["missed_deadlines"], r["histograms"]["end_to_end"]["p99_ns"] / 1e3


def main():
    guard = hold_cpu_dma_latency()
    ensure_cyclictest()  # installs Debian's rt-tests if missing
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=2, help="rounds (each: none, cpu, io)")
    ap.add_argument("--seconds", type=float, default=8)
    ap.add_argument("--only", default=None, help="one subject")
    a = ap.parse_args()
    subjects = ["processes", "threads", "lockstep", "bare chain", "cyclictest"]
    if a.only:
        subjects = [a.only]
    loads = ["none", "cpu", "io"]
    folder = tempfile.mkdtemp(prefix="fb-load-", dir=os.path.join(ROOT, "target"))
    results = {s: {l: [] for l in loads} for s in subjects}
    io_share = []
    for rnd in range(a.pairs):
        for subject in subjects:
            order = loads[rnd % 3:] + loads[:rnd % 3]
            for load in order:
                procs = start_load(load, folder)
                before = cpu_times()
                t0 = time.monotonic()
                try:
                    misses, p99 = run_subject(subject, a.seconds, folder)
                finally:
                    after = cpu_times()
                    stop_load(procs, folder)
                if load == "io":
                    d = {k: after[k] - before[k] for k in after}
                    total = sum(d.values()) or 1
                    io_share.append({k: 100.0 * d[k] / total for k in ("iowait", "irq", "softirq", "steal", "system")})
                results[subject][load].append((misses, p99))
                print(f"round {rnd + 1} {subject:10s} {load:4s}: misses {misses:5d}  p99 {p99:7.1f} µs  ({time.monotonic() - t0:.0f} s)",
                      flush=True)
    print()
    print("| subject | misses none / cpu / io (medians) | e2e p99 µs none / cpu / io | p99 cpu/none | p99 io/none | misses cpu/none | misses io/none |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for s in subjects:
        m = {l: statistics.median(x[0] for x in results[s][l]) for l in loads}
        p = {l: statistics.median(x[1] for x in results[s][l]) for l in loads}
        ratio = lambda a, b: f"{a / b:.2f}" if b else "–"
        print(f"| {s} | {m['none']:g} / {m['cpu']:g} / {m['io']:g} | {p['none']:.0f} / {p['cpu']:.0f} / {p['io']:.0f} | "
              f"{ratio(p['cpu'], p['none'])} | {ratio(p['io'], p['none'])} | {ratio(m['cpu'], max(m['none'], 1))} | {ratio(m['io'], max(m['none'], 1))} |")
    if io_share:
        avg = {k: statistics.mean(x[k] for x in io_share) for k in io_share[0]}
        print("during the io runs, % of all CPU time: " + ", ".join(f"{k} {v:.1f}" for k, v in avg.items()))
    shutil.rmtree(folder, ignore_errors=True)
    del guard


if __name__ == "__main__":
    main()
