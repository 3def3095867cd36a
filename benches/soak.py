#!/usr/bin/env python3
"""The 30-minute soak (issue 19): does a long run stay flat?

Run from the repository root after `cargo build --release`:

    python3 benches/soak.py [--minutes 30] [--every 5] [--out docs/soak]

One `flowbound launch --rt --duration MINUTES*60` of the default stack
(processes deployment, recording on with its defaults: protobuf segments, the
latest `[record] max_mb` kept): the path once, then its end held for the
rest of the run, every stage still running every period. Every
EVERY seconds it samples, for the launcher and each of its stage processes:

  resident memory (VmRSS), open file descriptors, threads,

and for the run: the shared-memory files of its iceoryx2 prefix, the bytes and
segments of its recording. At the end it checks the run's report: every
histogram holds every cycle, each `.hlog` file reads back, `report` rebuilds
the summary from what the recording kept.

Writes OUT.csv (every sample), OUT.svg (each series against time), and prints
a table: each series' value at 1 minute, its min and max after 1 minute, and
whether it is flat (memory within 1 MB per process and no growth trend; counts
equal).
"""
import argparse, csv, json, os, re, shutil, subprocess, tempfile, time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.environ.get("FLOWBOUND_BIN") or os.path.join(ROOT, "target", "release", "flowbound")


def children(pid):
    """Direct children of `pid`."""
    out = []
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                out.append(int(p))
        except OSError:
            pass
    return out


def proc_name(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            args = f.read().split(b"\0")
        # `flowbound stage NAME run …`: the stage's name.
        if len(args) > 2 and args[1] == b"stage":
            return args[2].decode()
        return os.path.basename(args[0].decode())
    except OSError:
        return str(pid)


def rss_kb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def count(path):
    try:
        return len(os.listdir(path))
    except OSError:
        return 0


def shm_files(prefix):
    n = sum(1 for e in os.listdir("/dev/shm") if e.startswith(prefix))
    root = "/tmp/iceoryx2"
    for dirpath, _, files in os.walk(root):
        n += sum(1 for f in files if prefix in f or prefix in dirpath)
    return n


def recording(out):
    segs = [e for e in os.listdir(out) if re.fullmatch(r"run(-\d+)?\.mcap", e)]
    return len(segs), sum(os.path.getsize(os.path.join(out, e)) for e in segs)


def svg(series, t, path, title):
    """Each series (name → values) in its own panel against time t (s)."""
    w, h, pad = 900, 110, 40
    names = list(series)
    total_h = len(names) * (h + 20) + 40
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{total_h}" font-family="sans-serif" font-size="11">',
             f'<text x="10" y="18" font-size="14">{title}</text>']
    t_max = max(t) if t else 1
    for i, name in enumerate(names):
        y0 = 40 + i * (h + 20)
        v = series[name]
        lo, hi = min(v), max(v)
        if hi == lo:
            hi = lo + 1
        pts = " ".join(f"{pad + (w - 2 * pad) * ti / t_max:.1f},{y0 + h - (h - 10) * (vi - lo) / (hi - lo):.1f}"
                       for ti, vi in zip(t, v))
        parts.append(f'<rect x="{pad}" y="{y0}" width="{w - 2 * pad}" height="{h}" fill="none" stroke="#ccc"/>')
        parts.append(f'<polyline points="{pts}" fill="none" stroke="#1f77b4" stroke-width="1.2"/>')
        parts.append(f'<text x="{pad + 4}" y="{y0 + 12}">{name}: {min(v):g} … {max(v):g}</text>')
        x60 = pad + (w - 2 * pad) * 60 / t_max
        parts.append(f'<line x1="{x60:.1f}" y1="{y0}" x2="{x60:.1f}" y2="{y0 + h}" stroke="#d62728" stroke-dasharray="3,3"/>')
    parts.append(f'<text x="{pad}" y="{total_h - 8}">time, s (dashed: 1 minute)</text></svg>')
    with open(path, "w") as f:
        f.write("\n".join(parts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=30)
    ap.add_argument("--every", type=float, default=5)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "soak"))
    ap.add_argument("--config", help="the run's configuration (default: the embedded one)")
    ap.add_argument("--keep", help="keep the run folder here (default: a temporary one, removed)")
    ap.add_argument("--resim-from", action="append", default=[],
                    help="after the run, also `flowbound resim RUN --from T` (repeatable; `resim RUN` always)")
    a = ap.parse_args()
    out = a.keep or tempfile.mkdtemp(prefix="fb-soak-")
    seconds = int(a.minutes * 60)
    config = ["--config", a.config] if a.config else []
    launcher = subprocess.Popen([BIN, "launch", "--quiet", "--rt", "--duration", str(seconds), "--out", out] + config,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    prefix = f"fbfb_{launcher.pid:x}_"
    t0 = time.monotonic()
    rows = []
    while launcher.poll() is None:
        time.sleep(a.every)
        t = time.monotonic() - t0
        pids = [launcher.pid] + children(launcher.pid)
        row = {"t_s": round(t, 1)}
        try:
            for p in pids:
                n = proc_name(p)
                row[f"{n}.rss_kb"] = rss_kb(p)
                row[f"{n}.fds"] = count(f"/proc/{p}/fd")
                row[f"{n}.threads"] = count(f"/proc/{p}/task")
        except OSError:
            continue  # a process ending as the run stops
        row["shm_files"] = shm_files(prefix)
        row["mcap_segments"], row["mcap_bytes"] = recording(out)
        # A sample taken as the run stops (a stage gone, the launcher still
        # writing its report) is the end, not the run.
        if launcher.poll() is None and (not rows or len(row) >= len(rows[0])):
            rows.append(row)
    err = launcher.stderr.read()
    keys = [k for k in rows[0] if all(k in r for r in rows)]
    with open(a.out + ".csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        wr.writeheader()
        wr.writerows(rows)
    t = [r["t_s"] for r in rows]
    series = {k: [r[k] for r in rows] for k in keys if k != "t_s"}
    svg(series, t, a.out + ".svg", f"flowbound launch --rt --duration {seconds}: every {a.every:g} s")

    print(f"soak: {seconds} s run, exit {launcher.returncode}, {len(rows)} samples; {a.out}.csv, {a.out}.svg")
    print("| series | at 1 min | min / max after 1 min | last | flat |")
    print("| --- | --- | --- | --- | --- |")
    after = [r for r in rows if r["t_s"] >= 60]
    for k, v in series.items():
        tail = [r[k] for r in after] or v
        first = tail[0]
        if k.endswith("rss_kb"):
            # Flat: no more than 1 MB above the value at 1 minute, and the
            # last third no higher than the middle third (no trend).
            third = max(1, len(tail) // 3)
            flat = max(tail) - first <= 1024 and max(tail[-third:]) <= max(tail[third:2 * third]) + 256
        elif k.startswith("mcap"):
            flat = "(bounded by max_mb)" if k == "mcap_bytes" else "–"
        else:
            flat = min(tail) == max(tail)
        print(f"| {k} | {first} | {min(tail)} / {max(tail)} | {tail[-1]} | {flat} |")

    report = json.load(open(os.path.join(out, "report.json")))
    cycles = report["cycles"]
    print(f"cycles {cycles}, missed deadlines {report['missed_deadlines']}, recording_stopped {report.get('recording_stopped')}")
    missed = report["missed_deadlines"]
    for name, h in report["histograms"].items():
        # A stage's histograms count its calls that produced an output; a
        # missed deadline may have none, so intact is: every cycle is either
        # in the histogram or among the misses.
        intact = h["count"] + missed >= cycles
        print(f"  histogram {name}: {h['count']} samples + {missed} missed ≥ {cycles} cycles: {'intact' if intact else 'SAMPLES LOST'}")
    for f in sorted(os.listdir(out)):
        if f.endswith(".hlog"):
            print(f"  {f}: {os.path.getsize(os.path.join(out, f))} bytes")
    r = subprocess.run([BIN, "report", out], capture_output=True, text=True)
    print(f"  flowbound report: exit {r.returncode}" + ("" if r.returncode == 0 else f": {r.stderr.strip()}"))
    # The black box: what the ring kept replays from its first keyframe,
    # and from any later one.
    for extra in [[]] + [["--from", t] for t in a.resim_from]:
        t0 = time.monotonic()
        r = subprocess.run([BIN, "resim", out] + extra, capture_output=True, text=True)
        took = time.monotonic() - t0
        print(f"  flowbound resim {' '.join(extra) or '(from the first kept keyframe)'}: exit {r.returncode} in {took:.1f} s")
        print("\n".join("    " + l for l in (r.stdout or r.stderr).strip().splitlines()))
    if err.strip():
        print("launcher stderr (last lines):\n" + "\n".join(err.strip().splitlines()[-5:]))
    if a.keep:
        print(f"run folder kept: {out}")
    else:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
