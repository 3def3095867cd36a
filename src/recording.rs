//! Working from a recording alone: `flowbound report` rebuilds a run's
//! `summary.json` and plots from its `run.mcap`, and `flowbound replay`
//! streams a recording to the live Foxglove server at its own pace.
//!
//! The trace rows are rebuilt from the recorded messages with the same
//! [`TraceRow::from_messages`] the recorder used, so a report from the
//! recording equals the run's own, bit for bit. A damaged recording is
//! reported as far as it is readable, and the damage is returned too.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use flowbound_flow::Mode;
use flowbound_messages::{
    FlowDiagnostics, JointState, PathProgress, ValveCommand, VelocityCommand, VelocityDemand,
};
use flowbound_model::config::{Config, ConfigError};
use flowbound_record::channels::RunMeta;
use flowbound_record::json::{self, JsonError, JsonValue};
use flowbound_record::live::{LiveChannel, LiveError, LiveServer};
use flowbound_record::mcap_in::{self, Damage, ReadError, RecordedMessage, Recording};
use flowbound_record::proto::{self, CycleRef, ProtoError, ProtoMessage};

use crate::report::{self, ReportError};
use crate::simulate::{self, Summary};
use crate::trace::TraceRow;
use flowbound_chain::launch::LaunchReport;

/// A recording that cannot be reported on or replayed.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The file cannot be read at all.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The file has no flowbound run metadata (not a flowbound recording, or
    /// cut before it).
    #[error("{path}: no `{}` metadata: not a flowbound recording", RunMeta::NAME)]
    NoMeta {
        /// The file.
        path: PathBuf,
    },
    /// The recorded configuration does not load.
    #[error("{path}: the recorded configuration: {source}")]
    Config {
        /// The file.
        path: PathBuf,
        /// Why.
        source: ConfigError,
    },
    /// A message does not decode.
    #[error("{path}: {topic} message {index}: {source}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// Its topic.
        topic: String,
        /// Its position on the topic, from 0.
        index: usize,
        /// Why.
        source: JsonError,
    },
    /// A protobuf message does not decode.
    #[error("{path}: {topic} message {index}: {source}")]
    DecodeProto {
        /// The file.
        path: PathBuf,
        /// Its topic.
        topic: String,
        /// Its position on the topic, from 0.
        index: usize,
        /// Why.
        source: ProtoError,
    },
    /// The cycle topics do not line up.
    #[error("{path}: {problem}")]
    Inconsistent {
        /// The file.
        path: PathBuf,
        /// What does not line up.
        problem: String,
    },
    /// The report could not be written.
    #[error(transparent)]
    Report(#[from] ReportError),
    /// The live server could not start.
    #[error(transparent)]
    Live(#[from] LiveError),
}

/// A run rebuilt from its recording.
#[derive(Debug)]
pub struct Rebuilt {
    /// The run's metadata.
    pub meta: RunMeta,
    /// The configuration it ran with.
    pub config: Config,
    /// Its trace rows.
    pub rows: Vec<TraceRow>,
    /// Whether the path completed.
    pub completed: bool,
    /// Where the file stopped being readable, if it did.
    pub damage: Option<Damage>,
    /// Cycles `/cycle` names whose messages the recording lacks (its sink
    /// dropped them), left out of the rows.
    pub unresolved_cycles: usize,
}

fn decode_topic<T: JsonValue>(
    rec: &Recording,
    path: &Path,
    topic: &str,
) -> Result<Vec<T>, RecordingError> {
    rec.topic(topic)
        .enumerate()
        .map(|(index, m): (usize, &RecordedMessage)| {
            json::decode(&m.data).map_err(|source| RecordingError::Decode {
                path: path.to_path_buf(),
                topic: topic.to_string(),
                index,
                source,
            })
        })
        .collect()
}

fn decode_proto<T: ProtoMessage>(
    rec: &Recording,
    path: &Path,
    topic: &str,
) -> Result<Vec<T>, RecordingError> {
    rec.topic(topic)
        .enumerate()
        .map(|(index, m)| {
            T::decode(&m.data).map_err(|source| RecordingError::DecodeProto {
                path: path.to_path_buf(),
                topic: topic.to_string(),
                index,
                source,
            })
        })
        .collect()
}

/// The complete cycles a protobuf recording names on `/cycle`, in order.
fn cycle_refs(rec: &Recording, path: &Path) -> Result<Vec<CycleRef>, RecordingError> {
    let schema = rec
        .channel_id(proto::CYCLE_TOPIC)
        .and_then(|id| rec.channels.get(&id))
        .map(|c| c.schema_name.clone())
        .unwrap_or_default();
    let mut refs = Vec::new();
    for (index, m) in rec.topic(proto::CYCLE_TOPIC).enumerate() {
        proto::decode_cycle_message(&schema, &m.data, &mut refs).map_err(|source| {
            RecordingError::DecodeProto {
                path: path.to_path_buf(),
                topic: proto::CYCLE_TOPIC.to_string(),
                index,
                source,
            }
        })?;
    }
    Ok(refs)
}

/// The messages of a protobuf topic by (tick, header seq), the key a
/// [`CycleRef`] names them by.
fn by_tick_and_seq<T: ProtoMessage + flowbound_messages::Topic>(
    rec: &Recording,
    path: &Path,
    topic: &str,
) -> Result<BTreeMap<(u64, u64), T>, RecordingError> {
    Ok(decode_proto::<T>(rec, path, topic)?
        .into_iter()
        .map(|m| ((m.header().tick, m.header().seq), m))
        .collect())
}

/// The messages a cycle names, by (tick, seq).
struct CycleTopics {
    states: BTreeMap<(u64, u64), JointState>,
    demands: BTreeMap<(u64, u64), VelocityDemand>,
    progress: BTreeMap<(u64, u64), PathProgress>,
    commands: BTreeMap<(u64, u64), VelocityCommand>,
    diagnostics: BTreeMap<(u64, u64), FlowDiagnostics>,
    valves: BTreeMap<(u64, u64), ValveCommand>,
}

impl CycleTopics {
    /// As the protobuf recording holds them.
    fn recorded(rec: &Recording, path: &Path) -> Result<Self, RecordingError> {
        Ok(CycleTopics {
            states: by_tick_and_seq(rec, path, "/joint_state")?,
            demands: by_tick_and_seq(rec, path, "/velocity_demand")?,
            progress: by_tick_and_seq(rec, path, "/path_progress")?,
            commands: by_tick_and_seq(rec, path, "/velocity_command")?,
            diagnostics: by_tick_and_seq(rec, path, "/flow_diagnostics")?,
            valves: by_tick_and_seq(rec, path, "/valve_command")?,
        })
    }

    /// As a replay regenerates them from a recording of the decisions.
    fn regenerated(path: &Path) -> Result<Self, RecordingError> {
        let inputs = crate::resim::Inputs::load(path).map_err(|e| RecordingError::Inconsistent {
            path: path.to_path_buf(),
            problem: format!(
                "the outputs are regenerated from the recorded decisions ([record] outputs = \"decisions\"), and the replay cannot: {e}"
            ),
        })?;
        fn keyed<T: flowbound_messages::Topic>(v: Vec<T>) -> BTreeMap<(u64, u64), T> {
            v.into_iter()
                .map(|m| ((m.header().tick, m.header().seq), m))
                .collect()
        }
        Ok(CycleTopics {
            states: keyed(inputs.states),
            demands: keyed(inputs.demands),
            progress: keyed(inputs.progress),
            commands: keyed(inputs.commands),
            diagnostics: keyed(inputs.diagnostics),
            valves: keyed(inputs.valves),
        })
    }
}

/// The trace rows of a protobuf recording: one per `/cycle` reference, from
/// the messages it names (recorded, or regenerated from the decisions).
fn protobuf_rows(
    rec: &Recording,
    path: &Path,
    dt_s: f64,
    decisions: bool,
) -> Result<(Vec<TraceRow>, bool, usize), RecordingError> {
    let cycles = cycle_refs(rec, path)?;
    let topics = match decisions {
        true => CycleTopics::regenerated(path)?,
        false => CycleTopics::recorded(rec, path)?,
    };
    let CycleTopics {
        states,
        demands,
        progress,
        commands,
        diagnostics,
        valves,
    } = topics;
    let mut rows = Vec::with_capacity(cycles.len());
    let mut completed = false;
    let mut unresolved = 0usize;
    for c in &cycles {
        let t = c.tick;
        let found = (
            states.get(&(t, c.state_seq)),
            demands.get(&(t, c.demand_seq)),
            progress.get(&(t, c.progress_seq)),
            commands.get(&(t, c.command_seq)),
            diagnostics.get(&(t, c.diagnostics_seq)),
            valves.get(&(t, c.valve_seq)),
        );
        let (Some(st), Some(de), Some(pr), Some(co), Some(di), Some(va)) = found else {
            // A ring that dropped the run's first segments: the first
            // cycles left may name messages that went with them; those
            // are not counted.
            if !(rec.missing_segments > 0 && rows.is_empty()) {
                // A batch the recording's sink dropped (the launch's
                // `recorder_dropped`): the cycle is left out and counted.
                unresolved += 1;
            }
            continue;
        };
        rows.push(TraceRow::from_messages(dt_s, st, de, co, di, va));
        // The trace ends with the path, as trace.csv does; but a ring that
        // dropped the run's start keeps its latest cycles, whose path end
        // (if any) is what remains of the run: all of them.
        if pr.complete != 0 {
            completed = true;
            if rec.missing_segments == 0 {
                break;
            }
        }
    }
    Ok((rows, completed, unresolved))
}

/// Rebuilds the run recorded in `path`: a run folder (every segment of its
/// recording) or one `.mcap` file.
pub fn rebuild(path: &Path) -> Result<Rebuilt, RecordingError> {
    let rec = mcap_in::read_run(path)?;
    let meta = rec.meta.clone().ok_or_else(|| RecordingError::NoMeta {
        path: path.to_path_buf(),
    })?;
    let config =
        Config::from_toml_str(&meta.config_toml, &format!("{} (recorded)", path.display()))
            .map_err(|source| RecordingError::Config {
                path: path.to_path_buf(),
                source,
            })?;
    let dt_s = config.boom().dt_s;
    if rec.channel_id(proto::CYCLE_TOPIC).is_some() {
        let decisions = meta.outputs == "decisions";
        let (rows, completed, unresolved_cycles) = protobuf_rows(&rec, path, dt_s, decisions)?;
        return Ok(Rebuilt {
            meta,
            config,
            rows,
            completed,
            damage: rec.damage,
            unresolved_cycles,
        });
    }
    let states: Vec<JointState> = decode_topic(&rec, path, "/joint_state")?;
    let demands: Vec<VelocityDemand> = decode_topic(&rec, path, "/velocity_demand")?;
    let progress: Vec<PathProgress> = decode_topic(&rec, path, "/path_progress")?;
    let commands: Vec<VelocityCommand> = decode_topic(&rec, path, "/velocity_command")?;
    let diagnostics: Vec<FlowDiagnostics> = decode_topic(&rec, path, "/flow_diagnostics")?;
    let valves: Vec<ValveCommand> = decode_topic(&rec, path, "/valve_command")?;
    // The recorder's rule: a cycle's valve command is the last valid one of
    // its tick.
    let mut valve_of_tick = BTreeMap::new();
    for v in valves.iter().filter(|v| v.valid != 0) {
        valve_of_tick.insert(v.header.tick, *v);
    }
    let n = [
        states.len(),
        demands.len(),
        progress.len(),
        commands.len(),
        diagnostics.len(),
    ];
    let complete_file = rec.damage.is_none();
    if complete_file && n.iter().any(|&k| k != n[0]) {
        return Err(RecordingError::Inconsistent {
            path: path.to_path_buf(),
            problem: format!("the cycle topics have different message counts {n:?}"),
        });
    }
    let mut rows = Vec::with_capacity(n[0]);
    let mut completed = false;
    for i in 0..*n.iter().min().expect("five topics") {
        let tick = states[i].header.tick;
        let ticks = [
            demands[i].header.tick,
            progress[i].header.tick,
            commands[i].header.tick,
            diagnostics[i].header.tick,
        ];
        if ticks.iter().any(|&t| t != tick) {
            return Err(RecordingError::Inconsistent {
                path: path.to_path_buf(),
                problem: format!("cycle {i}: the topics' ticks differ ({tick} vs {ticks:?})"),
            });
        }
        let Some(valve) = valve_of_tick.get(&tick) else {
            if complete_file {
                return Err(RecordingError::Inconsistent {
                    path: path.to_path_buf(),
                    problem: format!("cycle {i} (tick {tick}) has no valid valve command"),
                });
            }
            // Cut off before its valve command: the readable part ends here.
            break;
        };
        rows.push(TraceRow::from_messages(
            dt_s,
            &states[i],
            &demands[i],
            &commands[i],
            &diagnostics[i],
            valve,
        ));
        // The trace ends with the path, as trace.csv does.
        if progress[i].complete != 0 {
            completed = true;
            break;
        }
    }
    Ok(Rebuilt {
        meta,
        config,
        rows,
        completed,
        damage: rec.damage,
        unresolved_cycles: 0,
    })
}

/// The mode a recording names.
pub fn mode_of(meta: &RunMeta) -> Mode {
    if meta.mode == "unscaled" {
        Mode::Unscaled
    } else {
        Mode::Scaled
    }
}

/// What `flowbound report` produced.
#[derive(Debug)]
pub struct ReportOutcome {
    /// The summary.
    pub summary: Summary,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Where the recording stopped being readable, if it did.
    pub damage: Option<Damage>,
    /// Cycles left out because the recording lacks their messages.
    pub unresolved_cycles: usize,
}

/// `flowbound report RUN_DIR|RUN.mcap`: `summary.json` and the plots,
/// written beside the recording (a run folder's: every segment of it).
pub fn report(target: &Path) -> Result<ReportOutcome, RecordingError> {
    let dir = if target.is_dir() {
        target.to_path_buf()
    } else {
        target
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."))
    };
    let run = rebuild(target)?;
    let boom = run.config.boom();
    let summary = simulate::summarize(&boom, mode_of(&run.meta), &run.rows, run.completed);
    let figures = if run.rows.is_empty() {
        crate::plots::Figures::default()
    } else {
        report::write_summary_and_plots(&dir, &summary, &run.rows, boom.path.end_s())?
    };
    report::warn_not_drawn(&figures, run.rows.len());
    let mut files = figures.written;
    // A launch's folder: its latency figure, rebuilt from the `.hlog` files,
    // with the misses its report.json counted.
    let launch = LaunchReport::read(&dir).ok();
    let misses = launch.as_ref().map(|r| crate::plots::Misses {
        missed: r.missed_deadlines,
        cycles: r.cycles,
    });
    let title = match &launch {
        Some(r) => format!("launch ({}): latency by percentile", r.deployment),
        None => "latency by percentile".to_string(),
    };
    files.extend(report::write_latency(&dir, &title, boom.dt_s, misses)?);
    Ok(ReportOutcome {
        summary,
        files,
        damage: run.damage,
        unresolved_cycles: run.unresolved_cycles,
    })
}

/// What a replay sent.
#[derive(Debug, Clone, Copy)]
pub struct ReplayStats {
    /// Messages published.
    pub messages: u64,
    /// Recorded time covered, s.
    pub recorded_s: f64,
}

/// `flowbound replay`: serves the recording's channels at `addr` and, once a
/// viewer has connected, publishes every message at `speed` × its recorded
/// pace. `on_bound` is told the address; `stop` ends it early.
pub fn replay(
    path: &Path,
    addr: std::net::SocketAddr,
    speed: f64,
    on_bound: &mut dyn FnMut(std::net::SocketAddr),
    stop: &dyn Fn() -> bool,
) -> Result<(ReplayStats, Option<Damage>), RecordingError> {
    let rec = mcap_in::read_run(path)?;
    // The viewers' channels; the raw ones are for resim, not for Foxglove.
    let viewable: Vec<(u16, &LiveChannel)> = rec
        .channels
        .iter()
        .filter(|(_, c)| c.encoding != flowbound_record::raw::RAW_ENCODING)
        .map(|(id, c)| (*id, c))
        .collect();
    let index: BTreeMap<u16, usize> = viewable
        .iter()
        .enumerate()
        .map(|(i, (id, _))| (*id, i))
        .collect();
    let server = LiveServer::bind(
        addr,
        &format!("flowbound replay {}", path.display()),
        viewable.iter().map(|(_, c)| (*c).clone()).collect(),
    )?;
    on_bound(server.local_addr());
    while server.clients() == 0 {
        if stop() {
            server.shutdown();
            return Ok((
                ReplayStats {
                    messages: 0,
                    recorded_s: 0.0,
                },
                rec.damage,
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut order: Vec<&RecordedMessage> = rec.messages.iter().collect();
    order.sort_by_key(|m| m.log_time_ns);
    let t0 = order.first().map(|m| m.log_time_ns).unwrap_or(0);
    let start = Instant::now();
    let mut sent = 0u64;
    for m in &order {
        if stop() {
            break;
        }
        let due = Duration::from_secs_f64((m.log_time_ns - t0) as f64 / 1e9 / speed);
        let elapsed = start.elapsed();
        if due > elapsed {
            std::thread::sleep(due - elapsed);
        }
        if let Some(&ch) = index.get(&m.channel_id) {
            server.publish(ch, m.log_time_ns, &m.data);
            sent += 1;
        }
    }
    // Let the last messages reach the viewers before closing.
    std::thread::sleep(Duration::from_millis(200));
    server.shutdown();
    let recorded_s = order
        .last()
        .map(|m| (m.log_time_ns - t0) as f64 / 1e9)
        .unwrap_or(0.0);
    Ok((
        ReplayStats {
            messages: sent,
            recorded_s,
        },
        rec.damage,
    ))
}
