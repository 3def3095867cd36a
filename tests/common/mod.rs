//! Shared helpers for the integration tests.

use flowbound_rundir::LaunchReport;
use std::path::PathBuf;
use std::process::{Command, Output};

use flowbound::trace::TraceRow;

/// The `flowbound` binary built for this test run.
pub fn flowbound() -> Command {
    Command::new(env!("CARGO_BIN_EXE_flowbound"))
}

/// Runs `flowbound` with `args`.
pub fn run(args: &[&str]) -> Output {
    flowbound().args(args).output().expect("flowbound starts")
}

/// A fresh, empty temporary directory, removed by the guard.
pub struct TempDir(pub PathBuf);

impl TempDir {
    /// A new directory named after `tag`.
    pub fn new(tag: &str) -> Self {
        static COUNTER: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p =
            std::env::temp_dir().join(format!("flowbound-test-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }

    /// A path inside.
    pub fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The embedded default configuration text with one line replaced.
pub fn default_config_with(replace: &str, by: &str) -> String {
    let text = flowbound_model::config::DEFAULT_TOML;
    assert!(text.contains(replace), "the default config has `{replace}`");
    text.replacen(replace, by, 1)
}

/// The default configuration on a short path: the same boom, pump and
/// stack, the square of the default path shrunk to 0.5 m a side around its
/// middle and run at 1 s a side (0.2 s at each corner). It asks for up to
/// 340 l/min of the pump's 120 (the default path: 270), so the flow bound
/// binds on every side, and it completes in 6.2 s instead of 21 s: for the
/// tests whose property is about a whole run, not the default path's length.
pub fn short_path_config() -> String {
    default_config_with(
        "corners_m = [[0.0, 3.4, -2.2], [0.0, 4.9, -2.2], [0.0, 4.9, -0.7], [0.0, 3.4, -0.7]]",
        "corners_m = [[0.0, 4.0, -1.7], [0.0, 4.5, -1.7], [0.0, 4.5, -1.2], [0.0, 4.0, -1.2]]",
    )
    .replacen("segment_time_s = 4.0", "segment_time_s = 1.0", 1)
    .replacen("rest_time_s = 0.5", "rest_time_s = 0.2", 1)
}

/// `text` recording every message with its times (`[record] outputs =
/// "all"`): for the tests that check when things were published, which a
/// recording of the decisions does not keep.
pub fn all_outputs(text: &str) -> String {
    let from = "outputs = \"decisions\"";
    assert!(
        text.contains(from),
        "the configuration names [record] outputs"
    );
    text.replacen(from, "outputs = \"all\"", 1)
}

/// The embedded default recording every message ([`all_outputs`]),
/// written into `dir` as `all.toml`; its path.
pub fn all_outputs_file(dir: &TempDir) -> PathBuf {
    let path = dir.join("all.toml");
    std::fs::write(&path, all_outputs(flowbound_model::config::DEFAULT_TOML)).unwrap();
    path
}

/// [`short_path_config`] written into `dir` as `short.toml`; its path.
pub fn short_path_file(dir: &TempDir) -> PathBuf {
    let path = dir.join("short.toml");
    std::fs::write(&path, short_path_config()).unwrap();
    path
}

/// The trace `flowbound simulate --mode scaled` writes for the
/// configuration `text`, computed in this process by the very function
/// the command calls (no figures, no files).
pub fn reference_rows(text: &str) -> Vec<TraceRow> {
    let config = flowbound_model::Config::from_toml_str(text, "reference.toml")
        .unwrap_or_else(|e| panic!("{e}"));
    flowbound::simulate::run(&config, flowbound_flow::Mode::Scaled)
        .expect("the simulation runs")
        .rows
}

/// A launch shared by the tests of this binary that check the same run:
/// started by the first that asks for it, in its slot ([`paired`]), and
/// waited for by the others. Its folder is removed when the binary exits.
pub struct SharedRun {
    /// The run folder (`--out`).
    pub out: PathBuf,
    /// The launch's exit status and output.
    pub output: Output,
}

/// The embedded default (the X88 on its default path, `config/x88.toml`)
/// launched whole in the lockstep deployment: `reproduces…_in_lockstep`
/// checks it against the offline simulation, the machines' test checks it
/// as the X88's full launch.
pub fn default_lockstep_run() -> &'static SharedRun {
    static RUN: std::sync::OnceLock<SharedRun> = std::sync::OnceLock::new();
    RUN.get_or_init(|| {
        let dir = TempDir::new("shared-lockstep");
        let out = dir.join("run");
        let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/x88.toml");
        let output = launch(&out, &["--deployment", "lockstep", "--config", config]);
        remove_at_exit(dir);
        SharedRun { out, output }
    })
}

/// Removes `dir` when the test binary exits (a static's folder is never dropped).
fn remove_at_exit(dir: TempDir) {
    static DIRS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());
    extern "C" fn remove_all() {
        if let Ok(dirs) = DIRS.lock() {
            for d in dirs.iter() {
                let _ = std::fs::remove_dir_all(d);
            }
        }
    }
    let mut dirs = DIRS.lock().unwrap_or_else(|e| e.into_inner());
    if dirs.is_empty() {
        // SAFETY: registering a function that takes no arguments and only
        // removes folders; it runs once, as the process exits.
        unsafe { libc::atexit(remove_all) };
    }
    let dir = std::mem::ManuallyDrop::new(dir);
    dirs.push(dir.0.clone());
}

/// Pids of running processes whose command line contains every one of `parts`.
pub fn find_processes(parts: &[&str]) -> Vec<i32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
        if parts.iter().all(|p| cmdline.contains(p)) {
            pids.push(pid);
        }
    }
    pids
}

/// Waits (up to 20 s) until the launch into `out` has run `rows` cycles of
/// its path: the recorder has written that many rows of
/// `valve_commands.csv` (it writes in blocks, so a few more may have run).
pub fn wait_until_recorded(out: &std::path::Path, rows: usize) {
    wait_for(20.0, || {
        std::fs::read(out.join("valve_commands.csv"))
            .is_ok_and(|b| b.iter().filter(|&&c| c == b'\n').count() > rows)
            .then_some(())
    })
    .expect("the launch records its run");
}

/// Waits up to `secs` for `f` to return `Some`.
pub fn wait_for<T>(secs: f64, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let start = std::time::Instant::now();
    while start.elapsed().as_secs_f64() < secs {
        if let Some(v) = f() {
            return Some(v);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    None
}

/// The run's `report.json`.
pub fn report(dir: &std::path::Path) -> LaunchReport {
    LaunchReport::read(dir).unwrap_or_else(|e| panic!("{e}"))
}

/// Files in /dev/shm and /tmp/iceoryx2 left for `prefix`.
pub fn shm_left(prefix: &str) -> Vec<std::path::PathBuf> {
    flowbound_ipc::list_shm(prefix).unwrap_or_default()
}

/// Taken exclusively by [`serial`], shared by [`paired`].
static LOOPS: std::sync::RwLock<()> = std::sync::RwLock::new(());

/// Most launches the [`paired`] tests run at once: beyond that, on two
/// cores, the stacks' real-time stages leave their recorders (which run
/// without real time) too little time to drain their queues, and a
/// recording that lost messages no longer replays.
const LAUNCH_SLOTS: u32 = 3;

/// How many launch slots the [`paired`] tests hold now.
static SLOTS: (std::sync::Mutex<u32>, std::sync::Condvar) =
    (std::sync::Mutex::new(0), std::sync::Condvar::new());

/// The right to run real-time stacks: alone ([`serial`]) or beside other
/// [`paired`] tests.
pub struct LoopGuard {
    _alone: Option<std::sync::RwLockWriteGuard<'static, ()>>,
    _shared: Option<std::sync::RwLockReadGuard<'static, ()>>,
    slots: u32,
}

impl Drop for LoopGuard {
    fn drop(&mut self) {
        if self.slots > 0 {
            let mut n = SLOTS.0.lock().unwrap_or_else(|e| e.into_inner());
            *n -= self.slots;
            SLOTS.1.notify_all();
        }
    }
}

/// One test at a time for the tests that time real loops on this 2-core
/// machine (a stall's length, a neutral command within N frames, an outage).
pub fn serial() -> LoopGuard {
    LoopGuard {
        _alone: Some(LOOPS.write().unwrap_or_else(|e| e.into_inner())),
        _shared: None,
        slots: 0,
    }
}

/// For a test whose launch is checked only by what its recording says
/// happened (resim, the flow bound on every row, the step records): it may
/// run beside other such tests, [`LAUNCH_SLOTS`] launches at most, never
/// beside a [`serial`] one. The host's timing changes how far such a run
/// matches the offline simulation, not whether it passes.
pub fn paired() -> LoopGuard {
    paired_launches(1)
}

/// [`paired`], for a test that runs `n` launches at once.
pub fn paired_launches(n: u32) -> LoopGuard {
    assert!((1..=LAUNCH_SLOTS).contains(&n));
    {
        let mut used = SLOTS.0.lock().unwrap_or_else(|e| e.into_inner());
        while *used + n > LAUNCH_SLOTS {
            used = SLOTS.1.wait(used).unwrap_or_else(|e| e.into_inner());
        }
        *used += n;
    }
    LoopGuard {
        _alone: None,
        _shared: Some(LOOPS.read().unwrap_or_else(|e| e.into_inner())),
        slots: n,
    }
}

/// Runs `jobs` on `n` threads, each taking the next job as it is done
/// (`n` launches at a time, for a test that holds
/// [`paired_launches`]`(n)`); their results in the jobs' order. A job's
/// panic is the test's.
pub fn run_at_once<T: Send, F: FnOnce() -> T + Send>(
    n: usize,
    jobs: impl IntoIterator<Item = F>,
) -> Vec<T> {
    let jobs: Vec<F> = jobs.into_iter().collect();
    let count = jobs.len();
    let queue = std::sync::Mutex::new(jobs.into_iter().enumerate());
    let results = std::sync::Mutex::new((0..count).map(|_| None).collect::<Vec<Option<T>>>());
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..n.min(count))
            .map(|_| {
                s.spawn(|| {
                    loop {
                        let next = queue.lock().unwrap_or_else(|e| e.into_inner()).next();
                        let Some((i, job)) = next else { break };
                        let value = job();
                        results.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(value);
                    }
                })
            })
            .collect();
        for w in workers {
            if let Err(panic) = w.join() {
                std::panic::resume_unwind(panic);
            }
        }
    });
    results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|v| v.expect("every job ran"))
        .collect()
}

/// `flowbound launch --quiet --out OUT EXTRA…`, not yet started.
pub fn launch_cmd(out: &std::path::Path, extra: &[&str]) -> std::process::Command {
    let mut cmd = flowbound();
    cmd.args(["launch", "--quiet", "--out", out.to_str().unwrap()])
        .args(extra);
    cmd
}

/// Runs `flowbound launch --quiet --out OUT EXTRA…` to the end.
pub fn launch(out: &std::path::Path, extra: &[&str]) -> std::process::Output {
    launch_cmd(out, extra)
        .output()
        .expect("flowbound launch starts")
}

/// The run's trace rows.
pub fn trace(dir: &std::path::Path) -> Vec<TraceRow> {
    flowbound::trace::parse_csv(&std::fs::read_to_string(dir.join("trace.csv")).unwrap()).unwrap()
}

/// The run removed all of its shared memory.
pub fn assert_clean(r: &LaunchReport) {
    let prefix = &r.prefix;
    assert!(!prefix.is_empty());
    assert_eq!(r.shm_left, 0);
    assert!(
        shm_left(prefix).is_empty(),
        "shared memory left: {:?}",
        shm_left(prefix)
    );
}

/// Valve commands as recorded: (tick, published_ns, valid, spools).
pub fn valve_commands(dir: &std::path::Path) -> Vec<(u64, u64, u32, [f64; 4])> {
    let text = std::fs::read_to_string(dir.join("valve_commands.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let sp: Vec<f64> = f[4..8].iter().map(|v| v.parse().unwrap()).collect();
            (
                f[0].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].parse().unwrap(),
                [sp[0], sp[1], sp[2], sp[3]],
            )
        })
        .collect()
}

/// Lines of a CSV file of the run, without its header.
pub fn csv_rows(dir: &std::path::Path, name: &str) -> usize {
    std::fs::read_to_string(dir.join(name))
        .unwrap()
        .lines()
        .count()
        - 1
}

/// The run's `run.mcap` holds what its CSV files hold: every channel with a
/// schema; in a protobuf recording (the default) one `/cycle` reference per
/// trace row, each topic channel holding at least those messages (every
/// message, incomplete cycles' too) and every valve command and supply limit
/// of the CSV files; in a JSON one, one message per trace row on each cycle
/// topic and one per CSV line; log times in order on the viewers' JSON
/// channels; and `flowbound report` on it rebuilds the run's own
/// `summary.json` exactly.
pub fn assert_recording_matches(dir: &std::path::Path) {
    use flowbound_record::proto;
    let rec = flowbound_record::mcap_in::read(&dir.join("run.mcap")).expect("run.mcap readable");
    assert!(rec.complete && rec.damage.is_none(), "{:?}", rec.damage);
    let protobuf = rec.channel_id(proto::CYCLE_TOPIC).is_some();
    // Either: the keyframes' channel too.
    let expected_channels = if protobuf {
        proto::TOPICS.len() + 1 + 4 + 1
    } else {
        flowbound_record::channels::TOPICS.len() + flowbound_record::raw::RAW_TOPICS.len() + 1
    };
    assert_eq!(rec.channels.len(), expected_channels);
    for c in rec.channels.values() {
        let json = c.schema_encoding == "jsonschema";
        let raw = c.encoding == flowbound_record::raw::RAW_ENCODING;
        let pb = c.encoding == proto::ENCODING && c.schema_encoding == proto::ENCODING;
        assert!(
            !c.schema.is_empty() && !c.schema_name.is_empty() && (json || raw || pb),
            "{c:?}"
        );
        // The viewers' JSON channels are in log-time order; a topic channel
        // holds its topic in the order the recorder drained it (per
        // publisher).
        let times: Vec<u64> = rec.topic(&c.topic).map(|m| m.log_time_ns).collect();
        assert!(
            !json || times.windows(2).all(|w| w[0] <= w[1]),
            "{}: log times in order",
            c.topic
        );
    }
    let row_ticks: Vec<u64> = trace(dir).iter().map(|r| r.tick).collect();
    let rows = row_ticks.len();
    assert!(rows > 0);
    // A recording of the decisions keeps the outputs for the viewers, one
    // tick in `every` (and its scene no faster).
    let meta = rec.meta.as_ref().expect("run metadata");
    let record: flowbound_model::config::RecordConfig =
        flowbound_model::document::Document::parse(&meta.config_toml, "recorded")
            .unwrap()
            .take()
            .unwrap();
    let config = flowbound_model::Config::from_toml_str(&meta.config_toml, "recorded").unwrap();
    let rate_hz = 1.0 / config.boom().dt_s;
    let every = match meta.outputs.as_str() {
        "decisions" => record.viewer_every(rate_hz) as usize,
        _ => 1,
    };
    // At least the messages of the CSV rows' ticks — with decisions, of the
    // viewer ticks among them (a tick the clock skipped after a stall has
    // none, viewer tick or not).
    let at_least = |topic: &str, ticks: &[u64]| {
        let k = rec.topic(topic).count();
        if protobuf {
            let n = ticks.iter().filter(|t| **t % every as u64 == 0).count();
            assert!(k >= n, "{topic}: {k} messages for {n} viewer ticks");
        } else {
            assert_eq!(k, ticks.len(), "{topic}");
        }
    };
    if protobuf {
        let schema = &rec.channels[&rec.channel_id(proto::CYCLE_TOPIC).unwrap()].schema_name;
        let mut refs = Vec::new();
        for m in rec.topic(proto::CYCLE_TOPIC) {
            proto::decode_cycle_message(schema, &m.data, &mut refs).expect("/cycle decodes");
        }
        assert_eq!(refs.len(), rows, "/cycle vs trace.csv");
    }
    for topic in [
        "/joint_state",
        "/velocity_demand",
        "/path_progress",
        "/velocity_command",
        "/flow_diagnostics",
    ] {
        at_least(topic, &row_ticks);
    }
    let valves = match std::fs::read_to_string(dir.join("valve_commands.csv")) {
        Ok(text) => text
            .lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap().parse().unwrap())
            .collect(),
        Err(_) => row_ticks.clone(),
    };
    at_least("/valve_command", &valves);
    let supplies = if dir.join("supply_limits.csv").exists() {
        csv_rows(dir, "supply_limits.csv")
    } else {
        0
    };
    // Every live limit, whatever the recording keeps of the outputs.
    let k = rec.topic("/supply_limit").count();
    assert!(k >= supplies, "/supply_limit: {k} messages for {supplies}");
    // ≥ 25 Hz of scene over the recorded span (the viewers' rate, if lower).
    let boom = rec.topic("/boom").count() as f64;
    let span_s = rows as f64 / rate_hz;
    let scene_hz = (rate_hz / 40.0).min(rate_hz / every as f64);
    assert!(
        boom >= scene_hz * span_s - 2.0,
        "{boom} scenes over {span_s} s"
    );
    assert!(rec.topic("/tf").count() as f64 >= boom);
    assert!(rec.topic("/events").count() >= 1);
    assert!(rec.topic("/latency").count() as f64 >= span_s.floor());
    let before = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    let o = run(&["report", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let after = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    assert_eq!(before, after, "report rebuilds summary.json exactly");
}

/// `flowbound resim DIR` (the real binary) replays the whole run bit for bit,
/// whatever the host did while it ran; returns its table.
pub fn assert_resim_equal(dir: &std::path::Path) -> String {
    let o = run(&["resim", dir.to_str().unwrap()]);
    let table = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "resim of {}: {table}{}",
        dir.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(table.contains("bit for bit"), "{table}");
    table
}

/// The run's recorded inputs (its raw channels), as resim reads them.
pub fn recorded_inputs(dir: &std::path::Path) -> flowbound::resim::Inputs {
    flowbound::resim::Inputs::load(dir).expect("run.mcap holds the run's inputs")
}

/// Asserts that `rows` equal `reference` row for row before `until` (a
/// launch's first missed tick: timing decides after it); returns how many
/// rows were compared.
pub fn assert_equal_before(rows: &[TraceRow], reference: &[TraceRow], until: Option<u64>) -> usize {
    let limit = until.unwrap_or(u64::MAX);
    let mut n = 0;
    for (a, b) in rows.iter().filter(|r| r.tick < limit).zip(reference) {
        assert_eq!(a, b, "tick {} differs from the offline simulation", a.tick);
        n += 1;
    }
    n
}

/// A launch's trace equals the simulation's row for row before its first
/// missed deadline (`report.json` `first_missed_tick`), however early that
/// came; with no miss, the whole trace. Returns the rows compared.
pub fn assert_matches_simulation(
    rows: &[TraceRow],
    reference: &[TraceRow],
    report: &LaunchReport,
) -> usize {
    let first_miss = report.first_missed_tick;
    let n = assert_equal_before(rows, reference, first_miss);
    if first_miss.is_none() {
        assert_eq!(
            rows.len(),
            reference.len(),
            "a launch without a miss has every row of the simulation"
        );
    }
    n
}

/// A loopback TCP endpoint on a port free a moment ago (for a Zenoh listener).
pub fn free_endpoint() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    format!("tcp/{}", l.local_addr().unwrap())
}

/// The events of the run's recording, as their encoded text.
pub fn events(dir: &std::path::Path) -> Vec<String> {
    let rec = flowbound_record::mcap_in::read(&dir.join("run.mcap")).expect("run.mcap reads");
    rec.topic("/events")
        .map(|m| String::from_utf8_lossy(&m.data).to_string())
        .collect()
}

/// Of a run whose control stage was killed, the recorded plant ticks'
/// indices of the last fresh command and of the first neutral period of the
/// kill's: the last run of watchdog-neutral periods, to the end (a host
/// stall earlier in the run may have made the watchdog act before).
pub fn kill_neutral(ticks: &[flowbound_messages::PlantTick]) -> (usize, usize) {
    use flowbound_messages::AppliedSource;
    let neutral = ticks
        .iter()
        .rposition(|t| t.source != AppliedSource::WatchdogNeutral as u32)
        .map_or(0, |i| i + 1);
    assert!(neutral < ticks.len(), "a neutral period was recorded");
    let fresh = ticks[..neutral]
        .iter()
        .rposition(|t| t.source == AppliedSource::Fresh as u32)
        .expect("a fresh command before it");
    (fresh, neutral)
}
