//! What a launch starts, in which order and with which command line: the
//! built-in stages (or the one-process stack), the extra stages and the
//! Zenoh bridge, each a [`Supervised`] process.

use std::path::{Path, PathBuf};
use std::process::Command;

use flowbound_runtime::config::{Deployment, ExtraStage, StackConfig};
use flowbound_runtime::supervise::{Supervised, supervisor_args};

use super::options::{
    FLOWBOUND_BINARY, LaunchError, LaunchOptions, ZENOH_BRIDGE_NAME, ZENOH_BRIDGE_STAGE,
};
use crate::pump_share::{PUMP_BRIDGE_STAGE, PUMP_SHARE_STAGE};
use crate::stages::{StageId, plant_stage};
use flowbound_model::config::PumpShareConfig;

/// A process to start and supervise: a stage binary, the one-process stack,
/// or an extra stage.
pub(super) struct ProcessSpec {
    /// Its name in messages ("stage ik was killed by signal 9").
    name: String,
    /// The binary.
    binary: PathBuf,
    /// Arguments before the common stage arguments.
    args: Vec<String>,
    /// Arguments after `--` (an extra stage's own options).
    stage_args: Vec<String>,
    /// Ready markers it writes once its ports are open.
    ready: Vec<String>,
    /// The fault spec to pass (`--fault`), tests only.
    fault: Option<String>,
    /// A control stage: its death stops the run. (The Zenoh bridge is not
    /// one: its death is reported and the loop goes on.)
    control: bool,
}

pub(super) fn bin_dir(opts: &LaunchOptions) -> Result<PathBuf, LaunchError> {
    if let Some(d) = &opts.bin_dir {
        return Ok(d.clone());
    }
    let exe = std::env::current_exe()
        .map_err(|e| LaunchError::Start(format!("cannot find own executable: {e}")))?;
    // Test binaries live in target/<profile>/deps; the stage binaries one up.
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    if dir.join(FLOWBOUND_BINARY).exists() {
        Ok(dir)
    } else {
        Ok(dir.parent().map(Path::to_path_buf).unwrap_or(dir))
    }
}

/// The processes of `deployment`, in start order: the Zenoh bridge (so it
/// is subscribed before the first frame), the link to the pump arbiter
/// (with `[pump_share]`), extra and downstream stages, the clock last,
/// once every stage is connected.
pub(super) fn units(
    stack: &StackConfig,
    pump_share: Option<&PumpShareConfig>,
    dir: &Path,
    opts: &LaunchOptions,
) -> Vec<ProcessSpec> {
    let bridge = opts.zenoh.as_ref().map(|z| zenoh_unit(z, dir));
    // With the arbiter on another computer, the run's end of the Zenoh
    // link starts first: the link waits for the grants it brings.
    let share = pump_share.into_iter().flat_map(|p| {
        let remote = (!p.connect.is_empty()).then(|| pump_unit(PUMP_BRIDGE_STAGE, dir));
        remote.into_iter().chain([pump_unit(PUMP_SHARE_STAGE, dir)])
    });
    let extras = stack.stage.iter().map(|x| extra_unit(x, dir));
    bridge
        .into_iter()
        .chain(share)
        .chain(extras)
        .chain(chain_units(dir, opts))
        .collect()
}

/// An extra stage (`[[stack.stage]]`): its own binary, by path (relative
/// to the stage binaries' folder).
fn extra_unit(x: &ExtraStage, dir: &Path) -> ProcessSpec {
    let binary = Path::new(&x.binary);
    ProcessSpec {
        name: x.name.clone(),
        binary: if binary.is_absolute() {
            binary.to_path_buf()
        } else {
            dir.join(binary)
        },
        args: vec!["--name".into(), x.name.clone()],
        stage_args: x.args.clone(),
        ready: vec![x.name.clone()],
        fault: None,
        control: true,
    }
}

/// The link to the pump arbiter, or its Zenoh end (`stage`): control
/// processes (the death of either stops the run, as the grants then stop
/// reaching the flow stage).
fn pump_unit(stage: &str, dir: &Path) -> ProcessSpec {
    ProcessSpec {
        name: stage.into(),
        binary: dir.join(FLOWBOUND_BINARY),
        args: stage_args(stage, Vec::new()),
        stage_args: Vec::new(),
        ready: vec![stage.into()],
        fault: None,
        control: true,
    }
}

/// The Zenoh bridge: an observer, not a control stage.
fn zenoh_unit(z: &super::options::ZenohLaunch, dir: &Path) -> ProcessSpec {
    let mut args = vec!["--run-name".to_string(), z.run_name.clone()];
    for ep in &z.connect {
        args.extend(["--connect".to_string(), ep.clone()]);
    }
    for ep in &z.listen {
        args.extend(["--listen".to_string(), ep.clone()]);
    }
    ProcessSpec {
        name: ZENOH_BRIDGE_NAME.into(),
        binary: dir.join(FLOWBOUND_BINARY),
        args: stage_args(ZENOH_BRIDGE_STAGE, args),
        stage_args: Vec::new(),
        ready: vec![ZENOH_BRIDGE_NAME.into()],
        fault: None,
        control: false,
    }
}

/// The built-in chain: five stage processes, valve first and the clock
/// last, or one `flowbound stage stack` process.
fn chain_units(dir: &Path, opts: &LaunchOptions) -> Vec<ProcessSpec> {
    match opts.deployment {
        Deployment::Processes => {
            let fault_for = |name: &str| {
                opts.fault
                    .as_ref()
                    .filter(|(s, _)| s.name() == name)
                    .map(|(_, spec)| spec.clone())
            };
            let downstream_first = StageId::DOWNSTREAM.into_iter().rev();
            downstream_first
                .chain([StageId::Plant])
                .map(|id| {
                    let stage = match id {
                        StageId::Plant => plant_stage(opts.plant),
                        other => other.name(),
                    };
                    let mut args = Vec::new();
                    if opts.unscaled && id == StageId::Flow {
                        args.push("--unscaled".into());
                    }
                    if id == StageId::Plant {
                        args.extend(udp_overrides(opts));
                    }
                    ProcessSpec {
                        name: id.name().into(),
                        binary: dir.join(FLOWBOUND_BINARY),
                        args: stage_args(stage, args),
                        stage_args: Vec::new(),
                        ready: vec![id.name().into()],
                        fault: fault_for(id.name()),
                        control: true,
                    }
                })
                .collect()
        }
        d => {
            let mut args = vec![
                "--deployment".to_string(),
                d.name().to_string(),
                "--plant".into(),
                opts.plant.name().into(),
            ];
            if opts.unscaled {
                args.push("--unscaled".into());
            }
            args.extend(udp_overrides(opts));
            let fault = opts.fault.as_ref().map(|(s, spec)| {
                args.push("--name".into());
                args.push(s.name().into());
                spec.clone()
            });
            vec![ProcessSpec {
                name: format!("stack ({})", d.name()),
                binary: dir.join(FLOWBOUND_BINARY),
                args: stage_args("stack", args),
                stage_args: Vec::new(),
                ready: StageId::ALL.iter().map(|s| s.name().to_string()).collect(),
                fault,
                control: true,
            }]
        }
    }
}

/// `--udp-bind`, `--udp-peer` as given to `launch`: for the process that
/// plays the plant's role only (an extra stage or the Zenoh bridge does not
/// take them).
fn udp_overrides(opts: &LaunchOptions) -> Vec<String> {
    let mut args = Vec::new();
    if let Some(a) = opts.udp_bind {
        args.extend(["--udp-bind".to_string(), a.to_string()]);
    }
    if let Some(a) = opts.udp_peer {
        args.extend(["--udp-peer".to_string(), a.to_string()]);
    }
    args
}

/// `stage NAME ARGS…`: the command line of a built-in process.
fn stage_args(stage: &str, args: Vec<String>) -> Vec<String> {
    let mut all = vec!["stage".to_string(), stage.to_string()];
    all.extend(args);
    all
}

/// Starts `unit` under supervision, with the common stage arguments.
pub(super) fn spawn(
    unit: ProcessSpec,
    config_file: &Path,
    prefix: &str,
    opts: &LaunchOptions,
) -> Result<Supervised, LaunchError> {
    let mut cmd = Command::new(&unit.binary);
    cmd.args(&unit.args)
        .arg("--config")
        .arg(config_file)
        .arg("--prefix")
        .arg(prefix)
        .arg("--out")
        .arg(&opts.out)
        .args(supervisor_args());
    if opts.rt {
        // The launcher said once what the system refuses.
        cmd.arg("--rt").arg("--rt-quiet");
    } else {
        // Whatever the run's configuration file says.
        cmd.arg("--no-rt");
    }
    if let Some(spec) = &unit.fault {
        cmd.arg("--fault").arg(spec);
    }
    if !unit.stage_args.is_empty() {
        cmd.arg("--").args(&unit.stage_args);
    }
    Supervised::start(&unit.name, cmd, unit.ready, unit.control)
        .map_err(|e| LaunchError::Start(format!("cannot start {}: {e}", unit.binary.display())))
}

/// Moves the launcher (recorder, status line, report) off the CPUs the
/// stages are pinned to, so its work never lands on a real-time CPU. Where
/// nothing is pinned, or nothing would be left, it stays where it is.
pub(super) fn keep_off_rt_cpus(st: &StackConfig) {
    let pinned: Vec<usize> = st
        .cpus
        .iter()
        .copied()
        .chain(st.stage.iter().filter_map(|x| x.cpu))
        .collect();
    if pinned.is_empty() {
        return;
    }
    // SAFETY: sysconf with a valid name.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
    let free: Vec<usize> = (0..n.min(libc::CPU_SETSIZE as usize))
        .filter(|c| !pinned.contains(c))
        .collect();
    if free.is_empty() {
        return;
    }
    // SAFETY: cpu_set_t is plain data; CPU_SET writes within it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in free {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
}

/// The ready markers a run's processes may leave in the run folder: every
/// built-in stage's, every extra stage's, the pump link's, the Zenoh
/// bridge's.
pub(super) fn ready_markers(stack: &StackConfig) -> Vec<String> {
    StageId::ALL
        .iter()
        .map(|s| s.name().to_string())
        .chain(stack.stage.iter().map(|x| x.name.clone()))
        .chain([PUMP_SHARE_STAGE, PUMP_BRIDGE_STAGE, ZENOH_BRIDGE_NAME].map(String::from))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::config::PlantKind;

    fn opts(deployment: Deployment) -> LaunchOptions {
        LaunchOptions {
            record_limits: Default::default(),
            out: PathBuf::from("/tmp/unused"),
            rt: false,
            duration_s: None,
            unscaled: false,
            bin_dir: None,
            fault: None,
            deployment,
            progress: false,
            plant: PlantKind::Udp,
            udp_bind: Some("127.0.0.1:7400".parse().unwrap()),
            udp_peer: Some("127.0.0.1:7401".parse().unwrap()),
            live: None,
            config_name: "test".into(),
            record: false,
            zenoh: Some(super::super::options::ZenohLaunch {
                run_name: "r".into(),
                connect: vec![],
                listen: vec![],
            }),
        }
    }

    #[test]
    fn only_the_plant_gets_the_udp_addresses() {
        let mut config = StackConfig::default();
        config.stage.push(ExtraStage {
            name: "guard".into(),
            binary: "guard-bin".into(),
            priority: 70,
            cpu: None,
            args: vec![],
        });
        let dir = Path::new("/bin-dir");
        let has_udp = |u: &ProcessSpec| u.args.iter().any(|a| a == "--udp-bind");
        let procs = units(&config, None, dir, &opts(Deployment::Processes));
        let names: Vec<&str> = procs.iter().map(|u| u.name.as_str()).collect();
        assert_eq!(
            names,
            ["zenoh", "guard", "valve", "flow", "ik", "sensing", "plant"]
        );
        for u in &procs {
            assert_eq!(has_udp(u), u.name == "plant", "{}: {:?}", u.name, u.args);
        }
        assert!(
            procs[6]
                .args
                .starts_with(&["stage".into(), "udp-bridge".into()])
        );
        let one = units(&config, None, dir, &opts(Deployment::Lockstep));
        assert_eq!(one.len(), 3);
        assert!(has_udp(&one[2]) && !has_udp(&one[0]) && !has_udp(&one[1]));
        // A shared pump: its link starts after the bridge, before the
        // stages, in any deployment, and takes no UDP address.
        let mut share = PumpShareConfig {
            arbiter: "rig".into(),
            consumer: "a".into(),
            timeout_ms: 50.0,
            connect: vec![],
        };
        let shared = units(&config, Some(&share), dir, &opts(Deployment::Lockstep));
        assert_eq!(shared.len(), 4);
        assert_eq!(shared[1].name, "pump-share");
        assert!(shared[1].control && !has_udp(&shared[1]));
        assert!(
            shared[1]
                .args
                .starts_with(&["stage".into(), "pump-share".into()])
        );
        // The arbiter elsewhere: the run's Zenoh end first, then the link.
        share.connect = vec!["tcp/10.0.0.2:7450".into()];
        let remote = units(&config, Some(&share), dir, &opts(Deployment::Lockstep));
        let names: Vec<&str> = remote.iter().map(|u| u.name.as_str()).collect();
        assert_eq!(names[..3], ["zenoh", "pump-bridge", "pump-share"]);
    }
}
