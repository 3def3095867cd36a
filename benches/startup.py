#!/usr/bin/env python3
"""Misses at start-up: the stack's first 100 ms of path against a bare chain.

Run from the repository root after `cargo build --release`:

    python3 benches/startup.py [--runs 20] [--deployment processes]

Alternating, N times each:
- `flowbound launch` (real time by default, warm-up on, no MCAP): the
  deadlines missed in the path's first 100 ms (`report.json`
  `missed_first_100ms`, counted from the clock's recorded decisions);
- `flowbound stage bare-chain run --warmup 0 --cycles 100 --fifo 80`: a bare
  five-process iceoryx2 chain, cold, its first 100 periods (`lost`).

Prints both per run, the sums and the medians; `--no-warmup` runs the stack
with `[stack] warmup_periods = 0` for the before/after comparison.
"""
import argparse, json, os, re, shutil, statistics, subprocess, sys, tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")


def launch(deployment, warmup):
    out = tempfile.mkdtemp(prefix="fb-startup-")
    args = [os.path.join(BIN, "flowbound"), "launch", "--quiet", "--no-record",
            "--duration", "1", "--deployment", deployment, "--out", out]
    cfg = None
    if not warmup:
        text = subprocess.run([os.path.join(BIN, "flowbound"), "print-config"],
                              check=True, capture_output=True, text=True).stdout
        text = re.sub(r"^warmup_periods = \d+", "warmup_periods = 0", text, flags=re.M)
        fd, cfg = tempfile.mkstemp(suffix=".toml", prefix="fb-startup-")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        args += ["--config", cfg]
    subprocess.run(args, check=True, capture_output=True)
    with open(os.path.join(out, "report.json")) as f:
        r = json.load(f)
    shutil.rmtree(out, ignore_errors=True)
    if cfg:
        os.remove(cfg)
    return r["missed_first_100ms"]


def bare():
    o = subprocess.run([os.path.join(BIN, "flowbound"), "stage", "bare-chain", "run", "--warmup", "0",
                        "--cycles", "100", "--fifo", "80"],
                       check=True, capture_output=True, text=True).stdout
    return int(re.search(r"lost \(not back before the next period\): (\d+)", o).group(1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--deployment", default="processes")
    ap.add_argument("--no-warmup", action="store_true")
    a = ap.parse_args()
    stack, chain = [], []
    for i in range(a.runs):
        stack.append(launch(a.deployment, not a.no_warmup))
        chain.append(bare())
        print(f"run {i + 1:2}: stack {stack[-1]:3}  bare chain {chain[-1]:3}", flush=True)
    print(f"misses in the first 100 ms over {a.runs} runs ({a.deployment}, "
          f"warm-up {'off' if a.no_warmup else 'on'}): stack {sum(stack)} (median "
          f"{statistics.median(stack)}), bare chain {sum(chain)} (median {statistics.median(chain)})")


if __name__ == "__main__":
    sys.exit(main())
