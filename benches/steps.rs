//! Benchmarks of the hot-path steps and the whole offline run.
//!
//! `cargo bench --bench steps` prints, for each case, the median over 31
//! samples (and the min–max spread) of the time per call. These machines are
//! shared and noisy: read medians, compare ratios within one run.

use std::hint::black_box;
use std::time::Instant;

use flowbound::simulate::{Lockstep, run};
use flowbound_flow::{FlowStage, Mode, scale};
use flowbound_ik::IkStage;
use flowbound_messages::{
    FlowDiagnostics, JointState, PathProgress, VelocityCommand, VelocityDemand,
};
use flowbound_model::Config;

const SAMPLES: usize = 31;

/// Median, min and max ns per call of `f`, with `iters` calls per sample.
fn measure(iters: u64, mut f: impl FnMut()) -> (f64, f64, f64) {
    for _ in 0..iters.min(10_000) {
        f();
    }
    let mut per_call: Vec<f64> = (0..SAMPLES)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..iters {
                f();
            }
            start.elapsed().as_nanos() as f64 / iters as f64
        })
        .collect();
    per_call.sort_by(f64::total_cmp);
    (per_call[SAMPLES / 2], per_call[0], per_call[SAMPLES - 1])
}

fn report(name: &str, (median, min, max): (f64, f64, f64)) -> f64 {
    println!("{name:<40} median {median:>12.1} ns   [{min:.1} … {max:.1}]");
    median
}

/// Median, min and max ns of one ik + flow step of `config`'s machine at a
/// pose its offline run reaches by path parameter `at_s`.
fn ik_flow_step(config: &Config, at_s: f64) -> (f64, f64, f64) {
    let boom = config.boom();
    let mut sim = Lockstep::new(config, Mode::Scaled).unwrap();
    while sim.step().0.s < at_s {}
    let q = sim.plant().q();
    let state = JointState {
        q,
        tcp: boom.chain.forward(&q).to_array(),
        valid: 1,
        ..Default::default()
    };
    let progress = PathProgress {
        s: at_s,
        ..Default::default()
    };
    let mut ik = IkStage::new(&boom, &config.ik);
    let mut flow = FlowStage::new(&boom, Mode::Scaled);
    let (mut demand, mut command, mut out_progress, mut diagnostics) = (
        VelocityDemand::default(),
        VelocityCommand::default(),
        PathProgress::default(),
        FlowDiagnostics::default(),
    );
    measure(200_000, || {
        ik.compute(black_box(&state), black_box(&progress), &mut demand);
        flow.compute(
            &state,
            &demand,
            &mut command,
            &mut out_progress,
            &mut diagnostics,
        );
        black_box(&command);
    })
}

fn main() {
    let config = Config::embedded_default();
    let boom = config.boom();

    // One ik + flow step at a pose on the path (the X88: mid-segment 2),
    // for each shipped machine.
    // The eight-joint test machine is the messages' widest: its step is
    // the bound (≤ 1 µs) the issue sets.
    for (name, file, at_s) in [
        ("x88", None, 6.5),
        ("excavator", Some("config/excavator.toml"), 6.0),
        ("patu", Some("config/patu.toml"), 2.0),
        ("eight-joints", Some("tests/data/eight-joints.toml"), 3.0),
    ] {
        let config = match file {
            None => Config::embedded_default(),
            Some(f) => Config::from_file(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(f))
                .expect("a shipped machine"),
        };
        let joints = config.joints.0.len();
        report(
            &format!("ik + flow step, {name} ({joints} joints)"),
            ik_flow_step(&config, at_s),
        );
    }

    // The kinematics alone: the generic chain against the X88's closed form.
    {
        use flowbound_model::kinematics::Geometry;
        let analytic = Geometry {
            base_height_m: 1.2,
            base_radial_m: 0.4,
            links_m: [3.4, 2.3, 1.5],
        };
        let q = [0.3, 0.2, -1.4, -0.3, 0.0, 0.0, 0.0, 0.0];
        let chain = report(
            "forward + jacobian, generic chain",
            measure(1_000_000, || {
                black_box(boom.chain.forward(black_box(&q)));
                black_box(boom.chain.jacobian(black_box(&q)));
            }),
        );
        let closed = report(
            "forward + jacobian, X88 closed form",
            measure(1_000_000, || {
                black_box(analytic.forward(black_box(&q)));
                black_box(analytic.jacobian(black_box(&q)));
            }),
        );
        println!("{:<40} {:>19.2}", "  chain / closed form", chain / closed);
    }

    // The look-ahead decision at the default horizon (1 s of path = 1000 grid
    // points at 1 kHz), on the default path's flow-limited curve.
    {
        use flowbound_flow::lookahead::{Lookahead, limit_curve};
        let mut sc = config.scaling.clone();
        sc.max_speed_factor = 1.5;
        let q0 = flowbound_ik::start_pose(&boom, &config.ik).unwrap();
        let curve = limit_curve(&boom, &config.ik, q0, boom.pump_limit.min_m3s(), boom.dt_s);
        let mut la = Lookahead::new(&curve, boom.dt_s, &sc, boom.dt_s);
        let mut s = 0.0;
        report(
            "lookahead decision, 1 s horizon",
            measure(200_000, || {
                s = (s + 0.0007) % 17.0;
                black_box(la.decide(black_box(s), black_box(1.2)));
            }),
        );
    }

    // Algorithm 1 alone: cost should grow linearly with the actuator count.
    let mut per_actuator = Vec::new();
    for n in [4usize, 16, 64] {
        let flows: Vec<f64> = (0..n).map(|i| ((i as f64 * 0.7).sin()) * 2.0e-3).collect();
        let a = vec![1.5e-3; n];
        let b = vec![1.2e-3; n];
        let t = report(
            &format!("algorithm 1, {n} actuators"),
            measure(1_000_000, || {
                black_box(scale(
                    black_box(&flows),
                    black_box(&a),
                    black_box(&b),
                    black_box(2.0e-3),
                ));
            }),
        );
        per_actuator.push((n, t / n as f64));
    }
    for (n, t) in &per_actuator {
        println!(
            "{:<40} {t:>19.2} ns per actuator",
            format!("  algorithm 1, {n} actuators")
        );
    }

    // A trace row to CSV, as the recorder's files sink writes one a period:
    // through its line kept from row to row (a field equal to the last
    // row's is not formatted again), and through a fresh line each row.
    {
        use flowbound_chain::trace::CsvLine;
        let rows = run(&config, Mode::Scaled).unwrap().rows;
        let mut out = Vec::with_capacity(1 << 12);
        let mut line = CsvLine::new();
        let mut k = 0;
        let kept = report(
            "trace row to CSV, line kept",
            measure(200_000, || {
                out.clear();
                rows[k % rows.len()]
                    .write_csv_with(&mut line, &mut out)
                    .unwrap();
                k += 1;
                black_box(&out);
            }),
        );
        let fresh = report(
            "trace row to CSV, fresh line",
            measure(50_000, || {
                out.clear();
                rows[k % rows.len()].write_csv(&mut out).unwrap();
                k += 1;
                black_box(&out);
            }),
        );
        println!("{:<40} {:>19.2}", "  kept / fresh", kept / fresh);
    }

    // The whole simulate run (scaled), against real time.
    let mut cycles = 0usize;
    let (median, min, max) = measure(3, || {
        let r = run(&config, Mode::Scaled).unwrap();
        cycles = r.rows.len();
        black_box(r);
    });
    report("simulate --mode scaled (whole run)", (median, min, max));
    let simulated_s = cycles as f64 * boom.dt_s;
    println!(
        "{:<40} {:>19.0}× real time ({cycles} cycles, {simulated_s:.3} s simulated)",
        "  simulate speed",
        simulated_s / (median * 1e-9)
    );
}
