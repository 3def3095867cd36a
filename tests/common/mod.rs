//! Shared helpers for the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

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
        let p = std::env::temp_dir().join(format!("flowbound-test-{tag}-{}-{n}", std::process::id()));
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
