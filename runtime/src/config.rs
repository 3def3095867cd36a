//! `[stack]`: how the runtime deploys and times the stages — deadlines,
//! real time, the deployment, extra stage processes.
//!
//! The section is parsed and validated here (a [`Section`]), from the same
//! [`flowbound_model::Document`] the machine's crates read theirs from;
//! a launcher or a replay that needs it takes it from here.

use flowbound_model::document::{ConfigError, Section};
use serde::Deserialize;

/// `[stack]`: deadlines and real-time settings of the multi-process stack.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct StackConfig {
    /// A downstream stage whose input has not arrived this many control
    /// periods after the previous one treats it as missing (the valve stage
    /// then commands neutral spools).
    pub input_deadline_periods: f64,
    /// The plant's own watchdog: with no valid valve command for this many
    /// periods it puts the spools to neutral.
    pub command_timeout_periods: u32,
    /// Run with SCHED_FIFO, mlockall and the `/dev/cpu_dma_latency` hold
    /// (default; `flowbound launch --no-rt` runs without). Where the system
    /// refuses, the launch says so in one line and runs on.
    pub realtime: bool,
    /// SCHED_FIFO priorities: plant (the clock, highest), sensing, ik, flow,
    /// valve. By default each stage outranks the one before it, so a stage
    /// woken by its input preempts its publisher at once instead of waiting
    /// for it to finish its cycle (the hop costs only the wake-up).
    pub priorities: [i32; 5],
    /// Optional CPU per stage in the same order; empty for no pinning.
    pub cpus: Vec<usize>,
    /// How the stages are deployed (also `flowbound launch --deployment`).
    pub deployment: Deployment,
    /// What the clock does after a stall longer than a period.
    pub overrun: Overrun,
    /// Warm-up before the path starts: at least this many periods with the
    /// boom at rest, and until every stage has answered on time for 100
    /// periods in a row (0: none).
    pub warmup_periods: u32,
    /// Extra stage processes started and supervised with the five
    /// (`[[stack.stage]]`).
    pub stage: Vec<ExtraStage>,
}

impl StackConfig {
    /// The stages `priorities` and `cpus` list, in their order.
    pub const BUILT_IN_ORDER: [&'static str; 5] = ["plant", "sensing", "ik", "flow", "valve"];

    /// The SCHED_FIFO priority and CPU of stage `name`: a built-in stage's
    /// from `priorities` and `cpus`, an extra stage's from its
    /// `[[stack.stage]]`; any other stage gets the valve stage's priority
    /// and no CPU.
    pub fn priority_and_cpu(&self, name: &str) -> (i32, Option<usize>) {
        let valve = Self::BUILT_IN_ORDER.len() - 1;
        match Self::BUILT_IN_ORDER.iter().position(|n| *n == name) {
            Some(i) => (self.priorities[i], self.cpus.get(i).copied()),
            None => self
                .stage
                .iter()
                .find(|x| x.name == name)
                .map(|x| (x.priority, x.cpu))
                .unwrap_or((self.priorities[valve], None)),
        }
    }
}

impl Default for StackConfig {
    fn default() -> Self {
        StackConfig {
            input_deadline_periods: 1.5,
            command_timeout_periods: flowbound_stage::DEFAULT_COMMAND_TIMEOUT_PERIODS,
            realtime: true,
            priorities: [80, 76, 77, 78, 79],
            cpus: Vec::new(),
            deployment: Deployment::Processes,
            overrun: Overrun::Skip,
            warmup_periods: 200,
            stage: Vec::new(),
        }
    }
}

/// How the same stage code is deployed (`[stack] deployment`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Deployment {
    /// One process per stage over iceoryx2: isolation (the default).
    #[default]
    Processes,
    /// One process, one thread per stage, the same iceoryx2 ports.
    Threads,
    /// One real-time thread, clocked like the plant, calling the stages in
    /// order every period: the highest rates.
    Lockstep,
}

impl Deployment {
    /// The name used in config files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Deployment::Processes => "processes",
            Deployment::Threads => "threads",
            Deployment::Lockstep => "lockstep",
        }
    }
}

/// What the clock does after a stall of k > 1 periods (`[stack] overrun`).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Overrun {
    /// Resume at the next period boundary; the boom integrates the held
    /// command over the skipped periods, which are counted.
    #[default]
    Skip,
    /// Run the missed periods back to back (every one of them late).
    CatchUp,
}

/// One `[[stack.stage]]` entry: an extra stage process under supervision.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExtraStage {
    /// Its name (histograms, report, ready marker): letters, digits, `-`, `_`.
    pub name: String,
    /// Its binary: an absolute path, or relative to the folder of the
    /// `flowbound` binaries (e.g. `examples/pressure_guard`).
    pub binary: String,
    /// SCHED_FIFO priority under `--rt` (1–99).
    #[serde(default = "default_extra_priority")]
    pub priority: i32,
    /// CPU to pin it to, if any.
    #[serde(default)]
    pub cpu: Option<usize>,
    /// Its own options, passed after `--`.
    #[serde(default)]
    pub args: Vec<String>,
}

fn default_extra_priority() -> i32 {
    75
}

impl Section for StackConfig {
    const NAME: &'static str = "stack";

    fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let e = |key: &str, problem: String| ConfigError::new(file, key, problem);
        let st = self;
        if !(st.input_deadline_periods >= 1.0 && st.input_deadline_periods.is_finite()) {
            return Err(e(
                "stack.input_deadline_periods",
                format!(
                    "must be at least 1 period, got {}",
                    st.input_deadline_periods
                ),
            ));
        }
        if st.command_timeout_periods == 0 {
            return Err(e(
                "stack.command_timeout_periods",
                "must be at least 1".into(),
            ));
        }
        if let Some(p) = st.priorities.iter().find(|p| !(1..=99).contains(*p)) {
            return Err(e(
                "stack.priorities",
                format!("SCHED_FIFO priorities are 1..=99, got {p}"),
            ));
        }
        if !st.cpus.is_empty() && st.cpus.len() != 5 {
            return Err(e(
                "stack.cpus",
                format!("needs one CPU per stage (5) or none, got {}", st.cpus.len()),
            ));
        }
        const BUILT_IN: [&str; 7] = [
            "plant", "sensing", "ik", "flow", "valve", "launcher", "stack",
        ];
        for (i, x) in st.stage.iter().enumerate() {
            let key = |k: &str| format!("stack.stage[{i}].{k}");
            let ok = !x.name.is_empty()
                && x.name.len() <= 32
                && x.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
            if !ok {
                return Err(e(
                    &key("name"),
                    format!("must be 1-32 letters, digits, '-' or '_', got '{}'", x.name),
                ));
            }
            if BUILT_IN.contains(&x.name.as_str()) || st.stage[..i].iter().any(|y| y.name == x.name)
            {
                return Err(e(&key("name"), format!("'{}' is already taken", x.name)));
            }
            if x.binary.trim().is_empty() {
                return Err(e(&key("binary"), "must not be empty".into()));
            }
            if !(1..=99).contains(&x.priority) {
                return Err(e(
                    &key("priority"),
                    format!("SCHED_FIFO priorities are 1..=99, got {}", x.priority),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::document::Document;

    fn parse(text: &str) -> Result<StackConfig, ConfigError> {
        Document::parse(text, "t.toml")?.take()
    }

    #[test]
    fn absent_is_the_defaults_and_each_key_is_checked() {
        assert_eq!(
            parse("[control]\nrate_hz = 1.0\n").unwrap(),
            StackConfig::default()
        );
        for (text, key) in [
            (
                "[stack]\ninput_deadline_periods = 0.5\n",
                "stack.input_deadline_periods",
            ),
            (
                "[stack]\ncommand_timeout_periods = 0\n",
                "stack.command_timeout_periods",
            ),
            (
                "[stack]\npriorities = [80, 0, 77, 78, 79]\n",
                "stack.priorities",
            ),
            ("[stack]\ncpus = [1]\n", "stack.cpus"),
            ("[stack]\ndeployment = \"cluster\"\n", "stack.deployment"),
            ("[stack]\nwarmup = 3\n", "stack.warmup"),
            (
                "[[stack.stage]]\nname = \"valve\"\nbinary = \"x\"\n",
                "stack.stage[0].name",
            ),
            (
                "[[stack.stage]]\nname = \"g\"\nbinary = \"x\"\npriority = 100\n",
                "stack.stage[0].priority",
            ),
        ] {
            let e = parse(text).unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert_eq!(e.file, "t.toml");
        }
        let e = parse("[stack]\nrealtime = true\ncommand_timeout_periods = 0\n").unwrap_err();
        assert_eq!(e.line, Some(3), "{e}");
    }
}
