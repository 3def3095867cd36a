//! `run.mcap` written and read back, in both encodings: every channel has a
//! schema, every message decodes to exactly what was recorded (a protobuf
//! one by its schema alone, too), log times increase, and a cut or damaged
//! file yields what precedes the damage and says where.

use flowbound_messages::{Header, InputRef, JointState, StepRecord, SupplyLimit, ValveCommand};
use flowbound_model::config::Config;
use flowbound_record::channels::{Cycle, Record, RunMeta, TOPICS};
use flowbound_record::config::Encoding;
use flowbound_record::json;
use flowbound_record::mcap_in;
use flowbound_record::mcap_out::McapRecorder;
use flowbound_record::proto::{self, ProtoMessage};
use flowbound_record::raw::RawMessage;

const CYCLES: u64 = 3000;

/// The cycle references of a protobuf recording's `/cycle` batches.
fn cycle_refs(rec: &mcap_in::Recording) -> Vec<proto::CycleRef> {
    let id = rec.channel_id(proto::CYCLE_TOPIC).unwrap();
    let schema = &rec.channels[&id].schema_name;
    assert_eq!(schema, "flowbound.CycleRefBatch");
    let mut refs = Vec::new();
    for m in rec.topic(proto::CYCLE_TOPIC) {
        proto::decode_cycle_message(schema, &m.data, &mut refs).unwrap();
    }
    refs
}

fn cycle(tick: u64) -> Cycle {
    let mut c = Cycle::default();
    let t = 5_000_000_000 + tick * 1_000_000;
    for h in c.headers_mut() {
        h.tick = tick;
        h.seq = tick + 1;
        h.source_frame_ns = t;
        h.published_ns = t + 20_000;
    }
    c.state.q[..4].copy_from_slice(&[0.001 * tick as f64, 0.7, -1.2, 1.0 / (tick as f64 + 3.0)]);
    c.state.valid = 1;
    c.diagnostics.pump_limit_m3s = if tick < 1500 { 0.002 } else { 0.0015 };
    c.diagnostics.flow_req_total_m3s = 0.1 + 0.2;
    c.valve.valid = 1;
    c
}

fn write(path: &std::path::Path, encoding: Encoding) -> [u64; TOPICS.len()] {
    let config = Config::embedded_default();
    let mut rec = McapRecorder::create(path, &config.boom(), &meta(), encoding).unwrap();
    write_cycles(&mut rec, false);
    rec.finish().unwrap()
}

/// The step record of stage `k` (of four) in the cycle of `tick`.
fn step(tick: u64, k: u64) -> StepRecord {
    let t = 5_000_000_000 + tick * 1_000_000 + 3_000 * k;
    StepRecord {
        header: Header {
            seq: tick + 1,
            tick,
            published_ns: t,
            source_frame_ns: t,
            ..Default::default()
        },
        stage: StepRecord::name_field(["sensing", "ik", "flow", "valve"][k as usize]),
        call: 1,
        outcome: 1,
        trigger: InputRef {
            seq: tick + 1,
            tick,
            published_ns: t - 1_000,
        },
        ..Default::default()
    }
}

/// The step records of a protobuf recording, in order.
fn steps_of(rec: &mcap_in::Recording) -> Vec<StepRecord> {
    let id = rec.channel_id("/step_record").unwrap();
    let schema = &rec.channels[&id].schema_name;
    let k = proto::TOPICS
        .iter()
        .position(|(t, _)| *t == "/step_record")
        .unwrap();
    let mut steps = Vec::new();
    for m in rec.topic("/step_record") {
        proto::decode_topic_message(k, schema, &m.data, &mut |m| {
            let RawMessage::Step(s) = m else {
                panic!("not a step record")
            };
            steps.push(s)
        })
        .unwrap();
    }
    steps
}

fn meta() -> RunMeta {
    RunMeta {
        source: "test".into(),
        mode: "scaled".into(),
        deployment: "offline".into(),
        config_toml: "# the embedded default\n".into(),
        plant: "sim".into(),
        outputs: "all".into(),
    }
}

/// Writes the test run into `rec`, with four stages' step records a cycle
/// if `steps`.
fn write_cycles(rec: &mut McapRecorder, steps: bool) {
    for tick in 0..CYCLES {
        let c = cycle(tick);
        for k in (0..4).filter(|_| steps) {
            rec.write(&Record::Raw(RawMessage::Step(step(tick, k))))
                .unwrap();
        }
        // As the launcher does: every message as it came, then the cycle.
        for m in c.messages() {
            rec.write(&Record::Raw(m)).unwrap();
        }
        rec.write(&Record::Cycle(Box::new(c))).unwrap();
        rec.write(&Record::Valve(c.valve)).unwrap();
        if tick % 1000 == 10 {
            let s = SupplyLimit {
                header: c.state.header,
                limit_m3s: 0.0019,
                grant_seq: tick,
                share: 1,
                reserved: 0,
            };
            rec.write(&Record::Raw(RawMessage::Supply(s))).unwrap();
            rec.write(&Record::Supply(s)).unwrap();
        }
    }
}

fn dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("fb-mcap-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_recording_reads_back_exactly() {
    let d = dir("exact");
    let path = d.join("run.mcap");
    let counts = write(&path, Encoding::Json);
    let rec = mcap_in::read(&path).unwrap();
    assert!(rec.complete && rec.damage.is_none(), "{:?}", rec.damage);
    assert_eq!(rec.meta.as_ref().unwrap().mode, "scaled");
    let raw = flowbound_record::raw::RAW_TOPICS.len();
    assert_eq!(rec.channels.len(), TOPICS.len() + raw + 1);
    for c in rec.channels.values().filter(|c| c.encoding == "json") {
        assert!(!c.schema.is_empty() && !c.schema_name.is_empty(), "{c:?}");
        let _: serde_json::Value = serde_json::from_str(&c.schema).unwrap();
    }
    for (i, topic) in TOPICS.iter().enumerate() {
        let n = rec.topic(topic).count() as u64;
        assert_eq!(n, counts[i], "{topic}");
        let times: Vec<u64> = rec.topic(topic).map(|m| m.log_time_ns).collect();
        assert!(times.windows(2).all(|w| w[0] <= w[1]), "{topic} in order");
    }
    assert_eq!(rec.topic("/joint_state").count() as u64, CYCLES);
    assert_eq!(rec.topic("/valve_command").count() as u64, CYCLES);
    assert_eq!(rec.topic("/supply_limit").count(), 3);
    assert_eq!(rec.topic("/boom").count(), 75, "25 Hz");
    assert_eq!(rec.topic("/latency").count(), 2, "once a second");
    for (tick, m) in rec.topic("/joint_state").enumerate() {
        let s: JointState = json::decode(&m.data).unwrap();
        assert_eq!(s, cycle(tick as u64).state);
        assert_eq!(m.log_time_ns, s.header.published_ns);
    }
    let v: ValveCommand = json::decode(&rec.topic("/valve_command").last().unwrap().data).unwrap();
    assert_eq!(v, cycle(CYCLES - 1).valve);
    let events: Vec<String> = rec
        .topic("/events")
        .map(|m| {
            serde_json::from_slice::<serde_json::Value>(&m.data).unwrap()["message"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    assert!(
        events
            .iter()
            .any(|e| e.contains("pump limit changed: 120.0 → 90.0")),
        "{events:?}"
    );
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_cut_or_damaged_recording_yields_what_precedes_the_damage() {
    let d = dir("cut");
    let path = d.join("run.mcap");
    write(&path, Encoding::Json);
    let whole = std::fs::read(&path).unwrap();
    let full = mcap_in::read(&path).unwrap();

    let cut = d.join("cut.mcap");
    std::fs::write(&cut, &whole[..whole.len() / 2]).unwrap();
    let rec = mcap_in::read(&cut).unwrap();
    let damage = rec.damage.clone().expect("damage reported");
    assert!(!rec.complete);
    assert!(damage.offset > 8 && damage.offset < whole.len() as u64 / 2);
    assert!(damage.to_string().contains("cut.mcap"), "{damage}");
    assert!(
        damage
            .to_string()
            .contains(&format!("byte {}", damage.offset))
    );
    assert!(rec.messages.len() > 100 && rec.messages.len() < full.messages.len());
    assert_eq!(
        rec.messages[..],
        full.messages[..rec.messages.len()],
        "a prefix"
    );

    // A few bytes flipped inside a chunk's compressed data: caught by the
    // chunk's CRC, or by the decompressor.
    let mut broken = whole.clone();
    let chunk = {
        // Walk the records (opcode, length, body) to the first chunk past a third.
        let mut off = 8;
        loop {
            let len = u64::from_le_bytes(whole[off + 1..off + 9].try_into().unwrap()) as usize;
            if whole[off] == 0x06 && off > whole.len() / 3 {
                break off;
            }
            off += 9 + len;
        }
    };
    let mid = chunk + 200;
    for b in &mut broken[mid..mid + 4] {
        *b ^= 0x5a;
    }
    let bad = d.join("bad.mcap");
    std::fs::write(&bad, &broken).unwrap();
    let rec = mcap_in::read(&bad).unwrap();
    let damage = rec.damage.expect("damage reported");
    assert_eq!(damage.offset, chunk as u64, "{damage}");
    assert_eq!(rec.messages[..], full.messages[..rec.messages.len()]);

    let junk = d.join("junk.mcap");
    std::fs::write(&junk, b"time,s\n0,0\n").unwrap();
    assert!(matches!(
        mcap_in::read(&junk),
        Err(mcap_in::ReadError::NotMcap { .. })
    ));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_protobuf_recording_holds_every_message_once_and_its_schema_decodes_it() {
    use base64::Engine as _;
    let d = dir("proto");
    let path = d.join("run.mcap");
    let counts = write(&path, Encoding::Protobuf);
    let rec = mcap_in::read(&path).unwrap();
    assert!(rec.complete && rec.damage.is_none(), "{:?}", rec.damage);
    // Ten topic channels, /cycle, and the four derived JSON ones; no raw.
    // … and the keyframes' (their bytes, in either encoding).
    assert_eq!(rec.channels.len(), proto::TOPICS.len() + 1 + 4 + 1);
    assert!(
        rec.channels
            .values()
            .all(|c| c.encoding != "flowbound.raw"
                || c.topic == flowbound_record::raw::KEYFRAME_TOPIC)
    );
    assert_eq!(rec.topic("/joint_state").count() as u64, CYCLES);
    assert_eq!(counts[0], CYCLES);
    // The cycles' batches: as many as they fill.
    let refs = cycle_refs(&rec);
    assert_eq!(refs.len() as u64, CYCLES);
    assert_eq!(
        rec.topic(proto::CYCLE_TOPIC).count() as u64,
        CYCLES.div_ceil(proto::BATCH as u64)
    );
    assert_eq!(rec.topic("/supply_limit").count(), 3);
    assert_eq!(rec.topic("/boom").count(), 75, "25 Hz");
    let ch = &rec.channels[&rec.channel_id("/flow_diagnostics").unwrap()];
    assert_eq!(
        (
            ch.encoding.as_str(),
            ch.schema_encoding.as_str(),
            ch.schema_name.as_str()
        ),
        ("protobuf", "protobuf", "flowbound.FlowDiagnostics")
    );
    let id = rec.channel_id("/joint_state").unwrap();
    assert_eq!(rec.channel_types[&id], "flowbound.JointState.v5");
    // The schema as a generic reader has it (base64 over the WebSocket, the
    // binary FileDescriptorSet in the file) decodes the messages.
    let set = base64::engine::general_purpose::STANDARD
        .decode(&ch.schema)
        .unwrap();
    assert_eq!(set, proto::file_descriptor_set());
    let descriptors = proto::read_descriptor_set(&set).unwrap();
    for (tick, m) in rec.topic("/flow_diagnostics").enumerate() {
        let want = cycle(tick as u64).diagnostics;
        assert_eq!(
            flowbound_messages::FlowDiagnostics::decode(&m.data).unwrap(),
            want
        );
        let fields =
            proto::decode_with_descriptor(&descriptors, "FlowDiagnostics", &m.data).unwrap();
        let pump = &fields
            .iter()
            .find(|(n, _)| n == "pump_limit_m3s")
            .unwrap()
            .1;
        assert_eq!(pump, &vec![proto::Value::Double(want.pump_limit_m3s)]);
    }
    for (tick, m) in rec.topic("/joint_state").enumerate() {
        let s = JointState::decode(&m.data).unwrap();
        assert_eq!(s, cycle(tick as u64).state);
        assert_eq!(m.log_time_ns, s.header.published_ns);
    }
    let r = refs.last().unwrap();
    assert_eq!((r.tick, r.valve_seq), (CYCLES - 1, CYCLES));
    // Smaller than the JSON recording of the same run by far.
    let json_path = d.join("json.mcap");
    write(&json_path, Encoding::Json);
    let (p, j) = (
        std::fs::metadata(&path).unwrap().len(),
        std::fs::metadata(&json_path).unwrap().len(),
    );
    assert!(p * 2 < j, "protobuf {p} bytes, JSON {j}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_segmented_recording_is_whole_files_that_read_back_as_one() {
    let d = dir("segments");
    let single = d.join("single.mcap");
    let config = Config::embedded_default();
    let mut rec =
        McapRecorder::create(&single, &config.boom(), &meta(), Encoding::Protobuf).unwrap();
    write_cycles(&mut rec, true);
    rec.finish().unwrap();
    let one = mcap_in::read(&single).unwrap();

    let seg_dir = d.join("run");
    std::fs::create_dir_all(&seg_dir).unwrap();
    let first = seg_dir.join("run.mcap");
    let config = Config::embedded_default();
    let mut rec = McapRecorder::create_segmented(
        &first,
        &config.boom(),
        &meta(),
        Encoding::Protobuf,
        Some(100_000),
    )
    .unwrap();
    write_cycles(&mut rec, true);
    let paths = rec.segment_paths();
    rec.finish().unwrap();
    assert!(paths.len() >= 3, "{paths:?}");
    assert_eq!(paths[1], seg_dir.join("run-2.mcap"));
    assert_eq!(mcap_in::segments(&seg_dir), paths);
    // Each segment is a whole MCAP file: footer, metadata, every channel.
    for p in &paths {
        let r = mcap_in::read(p).unwrap();
        assert!(
            r.complete && r.damage.is_none(),
            "{}: {:?}",
            p.display(),
            r.damage
        );
        assert_eq!(r.meta.as_ref().unwrap().mode, "scaled");
        assert_eq!(r.channels.len(), one.channels.len());
        assert!(!r.messages.is_empty());
    }
    // Read as a run folder, the segments are the one recording.
    let all = mcap_in::read_run(&seg_dir).unwrap();
    assert!(all.complete && all.missing_segments == 0);
    for topic in ["/joint_state", "/valve_command"] {
        let a: Vec<&[u8]> = all.topic(topic).map(|m| &m.data[..]).collect();
        let b: Vec<&[u8]> = one.topic(topic).map(|m| &m.data[..]).collect();
        assert!(a == b, "{topic}: {} messages against {}", a.len(), b.len());
    }
    // A segment ends its batches: the same cycles and step records, in
    // more messages, every one written.
    assert_eq!(cycle_refs(&all), cycle_refs(&one));
    assert!(all.topic("/cycle").count() > one.topic("/cycle").count());
    let steps: Vec<StepRecord> = (0..CYCLES)
        .flat_map(|t| (0..4).map(move |k| step(t, k)))
        .collect();
    assert!(steps_of(&one) == steps, "the single file's step records");
    assert!(steps_of(&all) == steps, "the segments' step records");
    // Each batch is logged at the latest time it holds.
    for m in one.topic("/step_record") {
        let mut batch = Vec::new();
        proto::decode_steps(&m.data, &mut batch).unwrap();
        let latest = batch.iter().map(|s| s.header.published_ns).max();
        assert_eq!(Some(m.log_time_ns), latest);
    }
    // A ring that dropped the first segment says so.
    std::fs::remove_file(&first).unwrap();
    let rest = mcap_in::read_run(&seg_dir).unwrap();
    assert_eq!(rest.missing_segments, 1);
    assert!(rest.topic("/joint_state").count() < one.topic("/joint_state").count());
    std::fs::remove_dir_all(&d).unwrap();
}
