#!/usr/bin/env python3
"""The fault campaign: what the stack does under load and faults, in one table.

Run from the repository root, as root, after `cargo build --release`:

    python3 benches/faults.py [--seconds 8] [--out docs/faults.md]

Every case is one `flowbound launch --rt --duration S` (processes
deployment unless it says otherwise), bounded in time, on loopback only.
Each case's figures come from its own `report.json` and recording; a
baseline run comes right before each case (the same window), so load
cases compare with the host as it was then:

- CPU hog: two `yes > /dev/null` at normal priority (one per core).
- I/O hog: `dd` writing 1 MB blocks with fsync into the run's folder.
- A stage killed (SIGKILL to `flowbound stage ik`) mid-run.
- A NaN from ik (`--fault ik:nan@T`).
- Sensor faults (`--fault sensing:jump@T`, `stuck@T1..T2`, `pressure_zero@T`).
- A full disk: `--out` on a 5 MB tmpfs.

Columns: fault, what was injected, what the stack did, missed deadlines
(this run / its baseline), end-to-end p99 (µs, this / baseline),
safe-state latency (periods from the fault to neutral spools, from the
recording), data lost (what the recording lacks).
"""
import argparse, json, os, signal, subprocess, sys, tempfile, time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLOWBOUND = os.path.join(ROOT, "target", "release", "flowbound")


def launch(seconds, extra=(), out=None, during=None):
    """One launch; `during(proc, out)` runs while it does. Returns (rc, report, out)."""
    out = out or tempfile.mkdtemp(prefix="fb-faults-")
    run = os.path.join(out, "run")
    args = [FLOWBOUND, "launch", "--quiet", "--rt", "--duration", str(seconds), "--out", run, *extra]
    p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if during:
        during(p, run)
    _, err = p.communicate(timeout=seconds + 60)
    try:
        with open(os.path.join(run, "report.json")) as f:
            report = json.load(f)
    except OSError:
        report = None
    return p.returncode, report, run, err


def p99(report):
    h = (report or {}).get("histograms", {}).get("end_to_end")
    return h["p99_ns"] / 1e3 if h else float("nan")


def misses(report):
    return (report or {}).get("missed_deadlines", float("nan"))


def valve_commands(run):
    rows = []
    try:
        with open(os.path.join(run, "valve_commands.csv")) as f:
            next(f)
            for line in f:
                c = line.split(",")
                rows.append((int(c[0]), int(c[3])))
    except (OSError, StopIteration):
        pass
    return rows


def first_neutral_after(run, tick):
    """Periods from `tick` to the first neutral valve command at or after it."""
    for t, valid in valve_commands(run):
        if t >= tick and valid == 0:
            return t - tick
    return None


def wait_for_rows(run, rows, timeout=30):
    path = os.path.join(run, "trace.csv")
    end = time.time() + timeout
    while time.time() < end:
        try:
            with open(path) as f:
                if sum(1 for _ in f) > rows:
                    return
        except OSError:
            pass
        time.sleep(0.05)


def counters(report, stage, key):
    return dict((report or {}).get("stages", {}).get(stage, {}).get(key, []))


def ran_through(report, rc):
    """What a run under load did, from its report."""
    if not report:
        return f"no report, exit {rc}"
    return (f"ran its {report.get('cycles', 0)} cycles to the end, exit {rc}, "
            f"{report.get('skipped_periods', 0)} periods skipped")


def case_cpu_hog(seconds):
    hogs = [subprocess.Popen(["sh", "-c", "exec yes > /dev/null"]) for _ in range(2)]
    try:
        rc, r, run, _ = launch(seconds)
    finally:
        for h in hogs:
            h.kill()
    return rc, r, run, "2 × `yes` at normal priority", ran_through(r, rc), "–", "none"


def case_io_hog(seconds):
    holder = {}

    def during(p, run):
        wait_for_rows(run, 100)
        holder["dd"] = subprocess.Popen(
            ["sh", "-c", f"while :; do dd if=/dev/zero of={run}/hog bs=1M count=64 conv=fsync 2>/dev/null; done"]
        )

    try:
        rc, r, run, _ = launch(seconds, during=during)
    finally:
        if "dd" in holder:
            holder["dd"].kill()
    dropped = sum((r or {}).get("recorder_dropped", {}).values())
    return rc, r, run, "`dd` 64 MB blocks + fsync into the run folder", ran_through(r, rc), "–", f"{dropped} records dropped by the recorder"


def case_kill_ik(seconds):
    def during(p, run):
        wait_for_rows(run, 3000)
        pids = subprocess.run(["pgrep", "-f", f"flowbound stage ik .*{run}"], capture_output=True, text=True).stdout.split()
        for pid in pids:
            os.kill(int(pid), signal.SIGKILL)

    rc, r, run, _ = launch(seconds, during=during)
    plant = (r or {}).get("stages", {}).get("plant", {})
    # The plant's own measure: last valid command to the watchdog's neutral.
    latency = plant.get("watchdog_max_delay_ticks")
    did = f"run stopped, exit {rc}; plant watchdog neutral for {plant.get('watchdog_neutral_ticks', '?')} ticks"
    return rc, r, run, "SIGKILL to the ik process mid-run", did, latency, "none (recorded to the stop)"


def case_fault(seconds, spec, what, joint_key):
    ticks = spec.split("@")[1].split("..")
    tick, until = int(ticks[0]), int(ticks[-1])
    rc, r, run, _ = launch(seconds, ["--fault", spec])
    latency = first_neutral_after(run, tick)
    cmds = valve_commands(run)
    neutral = "valves neutral" if latency is not None else "valves never neutral"
    resumed = any(valid and t > until + 100 for t, valid in cmds)
    then = "valid commands again after it" if resumed else "no valid command after it"
    if spec.startswith("sensing"):
        c = counters(r, "sensing", "stage_counters")
        n = sum(v for k, v in c.items() if v)
        did = f"{n} frames implausible ({', '.join(k for k, v in c.items() if v)}); {neutral}; {then}"
    else:
        rej = (r or {}).get("stages", {}).get("flow", {}).get("rejected_inputs", "?")
        did = f"flow rejected {rej}; {neutral}; {then}"
    return rc, r, run, what, did, latency, "none"


def case_disk_full(seconds):
    mnt = tempfile.mkdtemp(prefix="fb-faults-disk-")
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=5m", "tmpfs", mnt]).returncode != 0:
        return 1, None, mnt, "5 MB tmpfs", "not run: mounting needs root", "–", "–"
    try:
        rc, r, run, _ = launch(seconds, out=mnt)
        stopped = (r or {}).get("recording_stopped") or {}
        hlogs = len([f for f in os.listdir(run) if f.endswith(".hlog")]) if os.path.isdir(run) else 0
        did = (f"recording stopped after {stopped.get('after_s', float('nan')):.1f} s ({stopped.get('reason', '?')}); "
               f"{(r or {}).get('cycles', 0)} cycles run; report.json and {hlogs} .hlog written; exit {rc}")
        lost = f"recording after {stopped.get('bytes', 0) / 1e6:.1f} MB"
        return rc, r, run, "`--out` on a 5 MB tmpfs", did, "–", lost
    finally:
        subprocess.run(["umount", mnt])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "faults.md"))
    a = ap.parse_args()
    s = a.seconds
    cases = [
        ("CPU load", lambda: case_cpu_hog(s)),
        ("I/O load", lambda: case_io_hog(s)),
        ("stage killed", lambda: case_kill_ik(s)),
        ("NaN command", lambda: case_fault(s, "ik:nan@3000", "`--fault ik:nan@3000`", None)),
        ("encoder jump", lambda: case_fault(s, "sensing:jump@3000", "`--fault sensing:jump@3000` (lift 10°)", None)),
        ("stuck encoders", lambda: case_fault(s, "sensing:stuck@2000..2600", "`--fault sensing:stuck@2000..2600`", None)),
        ("dead pressure sensor", lambda: case_fault(s, "sensing:pressure_zero@3000..3100", "`--fault sensing:pressure_zero@3000..3100`", None)),
        ("disk full", lambda: case_disk_full(s)),
    ]
    rows = []
    for name, run_case in cases:
        _, base, _, _ = launch(s)
        rc, r, run, what, did, latency, lost = run_case()
        row = (name, what, did, f"{misses(r)} / {misses(base)}", f"{p99(r):.0f} / {p99(base):.0f}",
               "–" if latency in (None, "–") else str(latency), lost)
        print(" | ".join(map(str, row)), flush=True)
        rows.append(row)
    uname = os.uname()
    # What a person wrote below the table (from `## Reading` on) is kept.
    kept = ""
    try:
        with open(a.out) as f:
            old = f.read()
        if "\n## Reading" in old:
            kept = old[old.index("\n## Reading"):]
    except OSError:
        pass
    with open(a.out, "w") as f:
        f.write("# The fault campaign\n\n")
        f.write(f"`python3 benches/faults.py --seconds {s:g}` on {uname.nodename} ({os.cpu_count()} CPUs, "
                f"Linux {uname.release}), {time.strftime('%Y-%m-%d')}. Every run `launch --rt --duration {s:g}`, "
                "processes deployment; each case right after its own baseline run (the same window), whose "
                "figures follow the slash. Safe-state latency: periods from the fault to the first neutral "
                "valve command in the recording (a killed stage: the plant's watchdog, from the last valid "
                "command to neutral spools). See the script's header for what each case does.\n\n")
        f.write("| fault | injected | what the stack did | missed deadlines (case / baseline) | e2e p99 µs (case / baseline) | safe-state latency (periods) | data lost |\n")
        f.write("| --- | --- | --- | --- | --- | --- | --- |\n")
        for row in rows:
            f.write("| " + " | ".join(map(str, row)) + " |\n")
        f.write(kept)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
