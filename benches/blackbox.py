#!/usr/bin/env python3
"""The black box's recording budgets (issue 33): bytes a minute and the
recorder's CPU, the decisions against every message.

Run from the repository root after `cargo build --release`:

    python3 benches/blackbox.py [--pairs 3] [--seconds 20] [--only 1k|10k]

1. At 1 kHz (the default stack, processes deployment): pairs of
   `launch --rt --duration S`, `[record] outputs = "all"` and
   `"decisions"` (the default), the order alternating from pair to pair.
   Per run: `run.mcap` bytes per minute of run (every segment), the same
   without each segment's summary section (schemas, channels, indexes:
   paid once per 128 MB segment, so about once an hour of a shift), and
   the recorder's CPU (`recorder_cpu_percent_of_one_core`), and what an
   8-hour shift of decisions comes to.
2. At 10 kHz, lockstep (`rate_hz = 10000`), the same pairs.

Prints each run, then medians over the pairs and the per-pair ratios'
median, against the budgets: ≤ 2 MB a minute at 1 kHz; the recorder
≤ 2 % of a core at 1 kHz and ≤ 5 % at 10 kHz. `/dev/cpu_dma_latency` is
held at 0 throughout.
"""
import argparse, json, os, re, shutil, statistics, subprocess, tempfile

from stack import hold_cpu_dma_latency  # benches/stack.py, beside this script

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "flowbound")


def config(outputs, rate_hz=None):
    text = subprocess.run([BIN, "print-config"], check=True, capture_output=True, text=True).stdout
    assert 'outputs = "decisions"' in text, "the default records the decisions"
    text = text.replace('outputs = "decisions"', f'outputs = "{outputs}"', 1)
    if rate_hz:
        text = re.sub(r"^rate_hz = [0-9.]+", f"rate_hz = {rate_hz:.1f}", text, flags=re.M)
    fd, path = tempfile.mkstemp(suffix=".toml", prefix="fb-bb-")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return path


def summary_bytes(path):
    """The bytes of an MCAP file's summary section (schemas, channels,
    statistics, indexes), from its footer: a segment pays them once, so a
    20 s run scaled to a minute counts them three times and a shift's
    128 MB segment about once an hour."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        f.seek(size - 8 - 20 - 9)
        footer = f.read(9 + 20 + 8)
    # Footer: opcode 0x02, length 20, summary_start, summary_offset_start, crc; then the magic.
    assert footer[0] == 0x02 and footer[-8:] == b"\x89MCAP0\r\n", f"{path}: no MCAP footer"
    summary_start = int.from_bytes(footer[9:17], "little")
    return 0 if summary_start == 0 else size - summary_start


def run(outputs, seconds, deployment="processes", rate_hz=None):
    cfg = config(outputs, rate_hz)
    out = tempfile.mkdtemp(prefix="fb-bb-")
    subprocess.run([BIN, "launch", "--quiet", "--rt", "--duration", str(seconds), "--deployment", deployment,
                    "--config", cfg, "--out", out], check=True, capture_output=True)
    with open(os.path.join(out, "report.json")) as f:
        r = json.load(f)
    segments = [os.path.join(out, e) for e in os.listdir(out) if e.endswith(".mcap")]
    assert segments, f"{out}: no recording"
    mcap = sum(os.path.getsize(p) for p in segments)
    summary = sum(summary_bytes(p) for p in segments)
    minutes = r["cycles"] / (rate_hz or 1000.0) / 60.0
    res = {"mb_per_min": mcap / 1e6 / minutes, "steady_mb_per_min": (mcap - summary) / 1e6 / minutes,
           "summary_mb": summary / 1e6 / len(segments), "cpu": r["recorder_cpu_percent_of_one_core"],
           "missed": r["missed_deadlines"], "cycles": r["cycles"]}
    shutil.rmtree(out, ignore_errors=True)
    os.remove(cfg)
    return res


def block(name, pairs, seconds, deployment, rate_hz, budget_mb, budget_cpu):
    runs = {"all": [], "decisions": []}
    for k in range(pairs):
        order = ["all", "decisions"] if k % 2 == 0 else ["decisions", "all"]
        for o in order:
            r = run(o, seconds, deployment, rate_hz)
            runs[o].append(r)
            print(f"  {name} pair {k + 1} {o:9}: {r['mb_per_min']:7.2f} MB/min ({r['steady_mb_per_min']:.2f} without "
                  f"the segment's {r['summary_mb']:.3f} MB summary), recorder {r['cpu']:5.2f} % of a core, "
                  f"{r['missed']} missed of {r['cycles']}", flush=True)
    keys = ("mb_per_min", "steady_mb_per_min", "summary_mb", "cpu")
    med = {o: {m: statistics.median(r[m] for r in v) for m in keys} for o, v in runs.items()}
    d = med["decisions"]
    # A shift: the steady bytes, and one summary per 128 MB segment.
    shift_mb = d["steady_mb_per_min"] * 480
    shift_mb += d["summary_mb"] * -(-shift_mb // 128)
    print(f"  {name}: decisions, an 8-hour shift: {shift_mb:.0f} MB ({d['steady_mb_per_min']:.3f} MB a minute "
          f"steady, {d['summary_mb']:.3f} MB of summary per 128 MB segment)")
    ratio = statistics.median(a["mb_per_min"] / d["mb_per_min"] for a, d in zip(runs["all"], runs["decisions"]))
    cpu_ratio = statistics.median(a["cpu"] / d["cpu"] for a, d in zip(runs["all"], runs["decisions"]))
    # The bytes budget is a shift's: judged on the steady minute.
    print(f"| {name} | {med['all']['mb_per_min']:.2f} MB/min, {med['all']['cpu']:.2f} % | "
          f"{d['mb_per_min']:.2f} MB/min ({d['steady_mb_per_min']:.2f} steady), {d['cpu']:.2f} % | "
          f"bytes {ratio:.1f}×, CPU {cpu_ratio:.1f}× | "
          + (f"≤ {budget_mb} MB/min steady: {'met' if d['steady_mb_per_min'] <= budget_mb else 'NOT met'}; "
             if budget_mb else "")
          + f"≤ {budget_cpu} %: {'met' if d['cpu'] <= budget_cpu else 'NOT met'} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--only", choices=["1k", "10k"], default=None, help="one block: 1 kHz or 10 kHz")
    a = ap.parse_args()
    hold = hold_cpu_dma_latency()  # held until the script exits
    print("| run | outputs = \"all\": median | \"decisions\": median | all / decisions (median of pairs) | budget |")
    if a.only in (None, "1k"):
        block("1 kHz, processes", a.pairs, a.seconds, "processes", None, 2.0, 2.0)
    if a.only in (None, "10k"):
        block("10 kHz, lockstep", a.pairs, a.seconds / 2, "lockstep", 10000, None, 5.0)
    del hold


if __name__ == "__main__":
    main()
