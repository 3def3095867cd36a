//! Sensor plausibility end to end: a failing sensor (`--fault
//! sensing:jump@T`, `stuck@T1..T2`, `pressure_zero@T`) is caught by the
//! sensing stage of the real stack, counted by joint and reason, is an event
//! in the recording, sends the valves neutral for exactly the implausible
//! frames, and the stage takes the values again once they are plausible.
//! Checked by what the recording says happened, so it holds on a loaded host.

use flowbound_messages::StepCall;
use flowbound_stage::InputFault;

use crate::common::{
    TempDir, assert_clean, assert_resim_equal, launch, paired, recorded_inputs, report,
    valve_commands,
};

/// The events of the run's recording, as their JSON text.
fn events(dir: &std::path::Path) -> Vec<String> {
    let rec = flowbound_record::mcap_in::read(&dir.join("run.mcap")).expect("run.mcap reads");
    rec.topic("/events")
        .map(|m| String::from_utf8_lossy(&m.data).to_string())
        .collect()
}

/// Launches with sensor fault `spec` and checks what the recording says:
/// `counter` (`implausible.<joint>.<reason>`) counts the implausible
/// frames, the first of them in `first`, none after the fault's last tick
/// `until`, each a sensing fallback whose tick no valid valve command came
/// from; the stage published valid states again after `until`.
fn sensor_fault(
    spec: &str,
    deployment: &str,
    counter: &str,
    first: std::ops::RangeInclusive<u64>,
    until: u64,
) -> u64 {
    let _paired = paired();
    let dir = TempDir::new(&format!("sensor-{}-{deployment}", &spec[..4]));
    let out = dir.join("run");
    let fault = format!("sensing:{spec}");
    let o = launch(
        &out,
        &[
            "--duration",
            "4",
            "--deployment",
            deployment,
            "--fault",
            &fault,
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    assert_clean(&r);
    let sensing = &r.stages["sensing"];
    let count = |name: &str| {
        sensing
            .stage_counters
            .iter()
            .find(|(n, _)| n == name)
            .map_or(0, |(_, v)| *v)
    };
    let found = count(counter);
    assert!(found >= 1, "{counter}: {:?}", sensing.stage_counters);
    let all: u64 = sensing.stage_counters.iter().map(|(_, v)| v).sum();
    assert_eq!(all, found, "only {counter}: {:?}", sensing.stage_counters);
    assert!(sensing.rejected_inputs >= found);

    let inputs = recorded_inputs(&out);
    let steps = inputs.steps_of("sensing");
    let implausible: Vec<u64> = steps
        .iter()
        .filter(|s| s.input_fault == InputFault::Implausible.code())
        .map(|s| s.header.tick)
        .collect();
    assert_eq!(
        implausible.len() as u64,
        found,
        "every one is in the recording"
    );
    assert!(
        first.contains(&implausible[0]),
        "first at {}, want {first:?}",
        implausible[0]
    );
    assert!(
        implausible.iter().all(|t| *t <= until),
        "released when the sensor is healthy: {implausible:?}"
    );
    assert!(
        steps
            .iter()
            .filter(|s| s.input_fault == InputFault::Implausible.code())
            .all(|s| s.outcome == 3 && s.fault_injected != 0),
        "an implausible frame is a fallback, on a faulted call"
    );
    let cmds = valve_commands(&out);
    for t in &implausible {
        assert!(
            !cmds.iter().any(|c| c.2 == 1 && c.0 == *t),
            "no valid valve command from the implausible frame of tick {t}"
        );
    }
    let recovered = steps
        .iter()
        .any(|s| s.call == StepCall::Step as u32 && s.header.tick > until && s.outcome == 1);
    assert!(
        recovered,
        "sensing published valid states after tick {until}"
    );
    let ev = events(&out);
    assert!(
        ev.iter()
            .any(|e| e.contains("implausible sensor values from tick")),
        "{ev:?}"
    );
    assert!(ev.iter().any(|e| e.contains("plausible again")), "{ev:?}");
    assert!(ev.iter().any(|e| e.contains(counter)), "{ev:?}");
    assert_resim_equal(&out);
    found
}

#[test]
fn an_encoder_jump_is_one_implausible_frame() {
    let found = sensor_fault(
        "jump@2000",
        "lockstep",
        "implausible.lift.jump",
        2000..=2000,
        2000,
    );
    assert_eq!(found, 1);
}

#[test]
fn a_pressure_sensor_reading_zero_is_implausible_while_it_does() {
    let found = sensor_fault(
        "pressure_zero@2000..2010",
        "lockstep",
        "implausible.lift.pressure",
        2000..=2000,
        2010,
    );
    assert_eq!(found, 11, "every frame of the fault, none after");
}

#[test]
fn stuck_encoders_are_found_while_commanded_to_move_in_processes_and_lockstep() {
    // The path's first segment moves the dipper: found within
    // `stuck_periods` = 200 frames of the encoders freezing (sooner if the
    // slow joint's counts had already stood still a few periods).
    for deployment in ["processes", "lockstep"] {
        sensor_fault(
            "stuck@1000..1600",
            deployment,
            "implausible.dipper.stuck",
            1000..=1200,
            1600,
        );
    }
}
