//! `[record]`: how much a run may record, and what happens when it cannot
//! record more — the section of the configuration file the recorder owns.
//!
//! A run records its bulk files (`run.mcap`, `trace.csv`,
//! `valve_commands.csv`, `supply_limits.csv`) until they reach `max_mb`, or
//! until the run's disk has less than `reserve_mb` free: what is kept back
//! is for the files every run must end with (`report.json`, the stages'
//! reports and histograms, the plots). Then the recording stops — closed,
//! so what was written stays valid — an event says why, the report says
//! so, and the control loop goes on (`on_full = "stop_recording"`) or
//! stops safely (`"stop_run"`: neutral valves, exit 1).

use crate::document::{ConfigError, Section};
use serde::Deserialize;

/// What a run does when its recording cannot grow.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum OnFull {
    /// Stop recording, keep controlling (the default).
    #[default]
    StopRecording,
    /// Stop the run safely (valves neutral), exit 1.
    StopRun,
}

impl OnFull {
    /// Its name in the file.
    pub fn name(self) -> &'static str {
        match self {
            OnFull::StopRecording => "stop_recording",
            OnFull::StopRun => "stop_run",
        }
    }
}

/// What a run keeps once its recording reaches `max_mb`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Keep {
    /// The start of the run: the recording stops there (`on_full` says
    /// what the run does), and resim can replay it.
    First,
    /// The latest `max_mb` (the default): the oldest closed segment is
    /// deleted for each new one, so a shift-long run always holds its last
    /// minutes. Resim needs the run's start, so it cannot replay a run
    /// whose first segment went; `report` and `replay` read what is left.
    #[default]
    Latest,
}

impl Keep {
    /// Its name in the file.
    pub fn name(self) -> &'static str {
        match self {
            Keep::First => "first",
            Keep::Latest => "latest",
        }
    }
}

/// How `run.mcap` encodes the stack's topics.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Encoding {
    /// Protobuf, schemas in the file (the default): every message of every
    /// topic once, exact, on one channel per topic.
    #[default]
    Protobuf,
    /// JSON text with JSON schemas for the complete cycles, plus the raw
    /// channels (every message as its bytes) for resim: readable with any
    /// JSON tool, about three times the bytes and several times the CPU.
    Json,
}

impl Encoding {
    /// Its name in the file.
    pub fn name(self) -> &'static str {
        match self {
            Encoding::Protobuf => "protobuf",
            Encoding::Json => "json",
        }
    }
}

/// What a recording keeps of the stages' outputs.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Outputs {
    /// What the host decided (the default): sensor frames (a simulated
    /// plant's headers only: its values are regenerated), every step
    /// record, the clock's decisions, live limits, operator inputs and
    /// keyframes, each output as a digest; the outputs themselves at
    /// `viewer_hz` for the viewers. `resim` and `report` regenerate the
    /// rest; the host's publication times of what is left out are not
    /// kept.
    #[default]
    Decisions,
    /// Every message of every topic, as it came, with its times: for
    /// field-level diffs and latency work.
    All,
}

impl Outputs {
    /// Its name in the file.
    pub fn name(self) -> &'static str {
        match self {
            Outputs::Decisions => "decisions",
            Outputs::All => "all",
        }
    }
}

/// `[record]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// The bulk files of one run together may reach this, MB (10⁶ bytes).
    pub max_mb: f64,
    /// The CSV files (`trace.csv`, `valve_commands.csv`,
    /// `supply_limits.csv`) together may reach this, MB; then they end and
    /// the recording goes on. `None`: a quarter of `max_mb`, so a run with
    /// no path end (operator mode, a whole shift) keeps its recording's
    /// ring turning instead of filling `max_mb` with text.
    pub csv_mb: Option<f64>,
    /// The recording stops while the run's disk has less than this free,
    /// MB: room for the reports, histograms and plots.
    pub reserve_mb: f64,
    /// What happens then.
    pub on_full: OnFull,
    /// How `run.mcap` encodes the topics.
    pub encoding: Encoding,
    /// The recording is written in segments of this size, MB: `run.mcap`,
    /// then `run-2.mcap`, `run-3.mcap`, …, each a whole MCAP file.
    pub segment_mb: f64,
    /// What is kept at `max_mb`.
    pub keep: Keep,
    /// Every this many seconds each stage (and the simulated plant) writes
    /// its whole state as a keyframe, from which `flowbound resim` replays
    /// a recording: the latest minutes of a shift whose start the ring
    /// dropped, or `resim --from T`.
    pub keyframe_s: f64,
    /// What the recording keeps of the stages' outputs.
    pub outputs: Outputs,
    /// With `outputs = "decisions"`: the rate of the outputs kept for the
    /// viewers (the plots, the 3D scene), Hz.
    pub viewer_hz: f64,
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            max_mb: 1024.0,
            csv_mb: None,
            reserve_mb: 4.0,
            on_full: OnFull::StopRecording,
            encoding: Encoding::Protobuf,
            segment_mb: 128.0,
            keep: Keep::Latest,
            keyframe_s: 10.0,
            outputs: Outputs::Decisions,
            viewer_hz: 10.0,
        }
    }
}

impl RecordConfig {
    /// `max_mb` in bytes.
    pub fn max_bytes(&self) -> u64 {
        (self.max_mb * 1e6) as u64
    }

    /// The CSV files' bound in bytes: `csv_mb`, or a quarter of `max_mb`.
    pub fn csv_bytes(&self) -> u64 {
        (self.csv_mb.unwrap_or(self.max_mb / 4.0) * 1e6) as u64
    }

    /// The keyframe period in control periods of `dt_s` (at least 1).
    pub fn keyframe_ticks(&self, dt_s: f64) -> u64 {
        ((self.keyframe_s / dt_s).round() as u64).max(1)
    }

    /// With `outputs = "decisions"`: one tick in this many has its outputs
    /// kept for the viewers (1: every one, as with `all`).
    pub fn viewer_every(&self, rate_hz: f64) -> u64 {
        match self.outputs {
            Outputs::All => 1,
            Outputs::Decisions => ((rate_hz / self.viewer_hz).round() as u64).max(1),
        }
    }

    /// `reserve_mb` in bytes.
    pub fn reserve_bytes(&self) -> u64 {
        (self.reserve_mb * 1e6) as u64
    }

    /// The segment size in bytes: `segment_mb`, or a quarter of `max_mb`
    /// if that is smaller, so a ring of the latest `max_mb` has segments to
    /// drop (at most a quarter of it is lost at a time).
    pub fn segment_bytes(&self) -> u64 {
        (self.segment_mb.min(self.max_mb / 4.0) * 1e6) as u64
    }
}

impl Section for RecordConfig {
    const NAME: &'static str = "record";

    fn validate(&self, file: &str) -> Result<(), ConfigError> {
        if !(self.max_mb.is_finite() && self.max_mb > 0.0) {
            return Err(ConfigError::new(
                file,
                "record.max_mb",
                format!("must be a finite number > 0, got {}", self.max_mb),
            ));
        }
        if let Some(csv) = self.csv_mb
            && !(csv.is_finite() && csv > 0.0 && csv <= self.max_mb)
        {
            return Err(ConfigError::new(
                file,
                "record.csv_mb",
                format!(
                    "must be a finite number > 0 and at most max_mb ({}), got {csv}",
                    self.max_mb
                ),
            ));
        }
        if !(self.segment_mb.is_finite() && self.segment_mb >= 0.1) {
            return Err(ConfigError::new(
                file,
                "record.segment_mb",
                format!("must be a finite number ≥ 0.1, got {}", self.segment_mb),
            ));
        }
        if !(self.keyframe_s.is_finite() && self.keyframe_s >= 0.01) {
            return Err(ConfigError::new(
                file,
                "record.keyframe_s",
                format!("must be a finite number ≥ 0.01, got {}", self.keyframe_s),
            ));
        }
        if !(self.viewer_hz.is_finite() && self.viewer_hz > 0.0) {
            return Err(ConfigError::new(
                file,
                "record.viewer_hz",
                format!("must be a finite number > 0, got {}", self.viewer_hz),
            ));
        }
        if !(self.reserve_mb.is_finite() && self.reserve_mb >= 0.0) {
            return Err(ConfigError::new(
                file,
                "record.reserve_mb",
                format!("must be a finite number ≥ 0, got {}", self.reserve_mb),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::document::Document;

    #[test]
    fn absent_is_the_defaults_and_each_key_is_checked() {
        let doc = Document::parse("[control]\nrate_hz = 1.0\n", "t.toml").unwrap();
        assert_eq!(doc.take::<RecordConfig>().unwrap(), RecordConfig::default());
        let take = |text: &str| {
            Document::parse(text, "t.toml")
                .unwrap()
                .take::<RecordConfig>()
        };
        let r =
            take("[record]\nmax_mb = 5\non_full = \"stop_run\"\nencoding = \"json\"\n").unwrap();
        assert_eq!(
            (r.max_bytes(), r.on_full, r.encoding),
            (5_000_000, OnFull::StopRun, Encoding::Json)
        );
        // The CSV files' bound: a quarter of max_mb, or as given.
        assert_eq!(
            (r.csv_bytes(), RecordConfig::default().csv_bytes()),
            (1_250_000, 256_000_000)
        );
        let r = take("[record]\nmax_mb = 8\ncsv_mb = 8\n").unwrap();
        assert_eq!(r.csv_bytes(), 8_000_000);
        for (text, key) in [
            ("[record]\nmax_mb = 0.0\n", "record.max_mb"),
            ("[record]\ncsv_mb = 0.0\n", "record.csv_mb"),
            ("[record]\nmax_mb = 10.0\ncsv_mb = 11.0\n", "record.csv_mb"),
            ("[record]\nreserve_mb = -1.0\n", "record.reserve_mb"),
            ("[record]\non_full = \"panic\"\n", "record.on_full"),
            ("[record]\nencoding = \"cbor\"\n", "record.encoding"),
            ("[record]\nsegment_mb = 0.05\n", "record.segment_mb"),
            ("[record]\nkeep = \"all\"\n", "record.keep"),
            ("[record]\nkeyframe_s = 0\n", "record.keyframe_s"),
            ("[record]\nviewer_hz = 0\n", "record.viewer_hz"),
            ("[record]\noutputs = \"some\"\n", "record.outputs"),
            ("[record]\nrotate = true\n", "record.rotate"),
        ] {
            let e = take(text).unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert!(e.line.is_some(), "{e}");
        }
    }
}
