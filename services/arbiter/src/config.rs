//! The pump arbiter's file (`flowbound arbiter --config FILE`): the supply,
//! how it is shared, and its consumers — flowbound stacks, which join by
//! name (`[pump_share]` in their own configuration), or demand profiles.
//!
//! ```toml
//! [arbiter]
//! name = "site"            # the pump: stacks join it as pump_share.arbiter
//! supply_lpm = 200
//! policy = "proportional"  # or "priority"
//! period_ms = 1
//! timeout_ms = 100         # a consumer silent this long gets nothing
//!
//! [[consumer]]
//! name = "boom"            # a stack with pump_share.consumer = "boom"
//! priority = 0
//!
//! [[consumer]]
//! name = "travel"
//! priority = 1
//! profile = "travel.csv"   # t_s,lpm: a demand the arbiter serves itself
//! ```

use std::path::{Path, PathBuf};

use flowbound_model::config::check_pump_name;
use flowbound_model::document::{ConfigError, Document};
use flowbound_model::units::lpm_to_m3s;
use serde::Deserialize;

use crate::profile::Profile;
use crate::{MAX_CONSUMERS, Policy};

/// `[arbiter] policy`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum PolicyName {
    /// [`Policy::Priority`].
    Priority,
    /// [`Policy::Proportional`].
    Proportional,
}

/// `[arbiter]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ArbiterSection {
    /// The pump's name (letters, digits, `-`, `_`; at most 24).
    pub name: String,
    /// The flow shared, l/min.
    pub supply_lpm: f64,
    /// How a short supply is shared.
    pub policy: PolicyName,
    /// The decision period, ms (default 1).
    #[serde(default = "default_period_ms")]
    pub period_ms: f64,
    /// A consumer silent this long gets nothing, ms (default 100).
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: f64,
    /// Zenoh endpoints to listen on for consumers on other computers
    /// (`tcp/HOST:PORT`); empty (the default): this computer's only.
    #[serde(default)]
    pub listen: Vec<String>,
}

fn default_period_ms() -> f64 {
    1.0
}

fn default_timeout_ms() -> f64 {
    100.0
}

/// `[[consumer]]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ConsumerSection {
    /// Its name: a stack's `pump_share.consumer`, or the profile's label.
    pub name: String,
    /// 0 is served first (priority policy); default 0.
    #[serde(default)]
    pub priority: u8,
    /// A demand profile CSV (`t_s,lpm`), relative to this file: the
    /// consumer is then not a stack but this demand.
    #[serde(default)]
    pub profile: Option<PathBuf>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSections {
    arbiter: ArbiterSection,
    #[serde(rename = "consumer", default)]
    consumers: Vec<ConsumerSection>,
}

/// One consumer, checked.
#[derive(Debug, Clone)]
pub struct Consumer {
    /// Its name.
    pub name: String,
    /// Its key in the messages ([`consumer_key`]).
    pub key: u64,
    /// Its priority.
    pub priority: u8,
    /// Its demand profile, if it is one.
    pub profile: Option<Profile>,
}

/// The arbiter's file, checked.
#[derive(Debug, Clone)]
pub struct ArbiterConfig {
    /// The file it came from.
    pub file: String,
    /// `[arbiter]`.
    pub arbiter: ArbiterSection,
    /// Its consumers, in order.
    pub consumers: Vec<Consumer>,
}

impl ArbiterConfig {
    /// The supply, m³/s.
    pub fn supply_m3s(&self) -> f64 {
        lpm_to_m3s(self.arbiter.supply_lpm)
    }

    /// The sharing policy.
    pub fn policy(&self) -> Policy {
        match self.arbiter.policy {
            PolicyName::Priority => Policy::Priority,
            PolicyName::Proportional => Policy::Proportional,
        }
    }

    /// The decision period, ns.
    pub fn period_ns(&self) -> u64 {
        (self.arbiter.period_ms * 1e6).round() as u64
    }

    /// The consumers' timeout, ns.
    pub fn timeout_ns(&self) -> u64 {
        (self.arbiter.timeout_ms * 1e6).round() as u64
    }

    /// Reads and checks the file at `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let doc = Document::read(path)?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_document(&doc, base)
    }

    /// Checks a parsed file; profiles are read relative to `base`.
    pub fn from_document(doc: &Document, base: &Path) -> Result<Self, ConfigError> {
        doc.deny_unknown_sections(&["arbiter", "consumer"])?;
        let f: FileSections = doc.sections_as()?;
        let a = &f.arbiter;
        check_name(doc, "arbiter.name", &a.name)?;
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(doc.error(key, format!("must be a finite number > 0, got {v}")))
            }
        };
        positive("arbiter.supply_lpm", a.supply_lpm)?;
        if !(a.period_ms.is_finite() && a.period_ms >= 0.1) {
            return Err(doc.error(
                "arbiter.period_ms",
                format!("must be a number ≥ 0.1, got {}", a.period_ms),
            ));
        }
        positive("arbiter.timeout_ms", a.timeout_ms)?;
        if a.timeout_ms < 2.0 * a.period_ms {
            return Err(doc.error(
                "arbiter.timeout_ms",
                format!(
                    "must be at least two periods ({} ms), got {}",
                    2.0 * a.period_ms,
                    a.timeout_ms
                ),
            ));
        }
        if f.consumers.is_empty() || f.consumers.len() > MAX_CONSUMERS {
            return Err(doc.error(
                "consumer",
                format!(
                    "needs 1 to {MAX_CONSUMERS} [[consumer]] tables, got {}",
                    f.consumers.len()
                ),
            ));
        }
        let mut consumers: Vec<Consumer> = Vec::new();
        for (i, c) in f.consumers.iter().enumerate() {
            let key = format!("consumer[{i}].name");
            check_name(doc, &key, &c.name)?;
            if consumers.iter().any(|o| o.name == c.name) {
                return Err(doc.error(key, format!("`{}` is listed twice", c.name)));
            }
            let profile = match &c.profile {
                None => None,
                Some(p) => Some(
                    Profile::read(&base.join(p))
                        .map_err(|e| doc.error(format!("consumer[{i}].profile"), e.to_string()))?,
                ),
            };
            consumers.push(Consumer {
                name: c.name.clone(),
                key: consumer_key(&c.name),
                priority: c.priority,
                profile,
            });
        }
        Ok(ArbiterConfig {
            file: doc.file().to_string(),
            arbiter: f.arbiter,
            consumers,
        })
    }
}

/// A pump's or consumer's name, checked as `[pump_share]` checks it.
fn check_name(doc: &Document, key: &str, name: &str) -> Result<(), ConfigError> {
    check_pump_name(name).map_err(|p| doc.error(key, p))
}

/// A consumer's key in the pump's messages: the 64-bit FNV-1a hash of its
/// name (never 0, which means "none").
pub fn consumer_key(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h.max(1)
}

/// The iceoryx2 prefix of pump `name`: every consumer of the pump and its
/// arbiter meet there, apart from any run's own prefix.
pub fn pump_prefix(name: &str) -> String {
    format!("fbpump_{name}_")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<ArbiterConfig, String> {
        // A folder per call: the tests run at once, and one truncating the
        // file another reads was a failure seen in CI.
        static CALLS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let k = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("fb-arb-{}-{k}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("travel.csv"), "t_s,lpm\n0,0\n1,50\n").unwrap();
        let doc = Document::parse(text, "pump.toml").map_err(|e| e.to_string())?;
        ArbiterConfig::from_document(&doc, &dir).map_err(|e| e.to_string())
    }

    const GOOD: &str = "[arbiter]\nname = \"site\"\nsupply_lpm = 120\npolicy = \"priority\"\n\n\
        [[consumer]]\nname = \"boom\"\n\n[[consumer]]\nname = \"travel\"\npriority = 1\nprofile = \"travel.csv\"\n";

    #[test]
    fn a_good_file() {
        let c = load(GOOD).unwrap();
        assert_eq!(c.policy(), Policy::Priority);
        assert_eq!(c.period_ns(), 1_000_000);
        assert_eq!(c.timeout_ns(), 100_000_000);
        assert!((c.supply_m3s() - 0.002).abs() < 1e-15);
        assert_eq!(c.consumers.len(), 2);
        assert!(c.consumers[0].profile.is_none());
        let travel = c.consumers[1].profile.as_ref().unwrap();
        assert!((travel.demand_m3s(1.0) - lpm_to_m3s(50.0)).abs() < 1e-15);
        assert_ne!(c.consumers[0].key, c.consumers[1].key);
        assert_eq!(pump_prefix("site"), "fbpump_site_");
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let e = |from: &str, to: &str| load(&GOOD.replace(from, to)).unwrap_err();
        let err = e("supply_lpm = 120", "supply_lpm = -1");
        assert!(
            err.contains("pump.toml") && err.contains("arbiter.supply_lpm"),
            "{err}"
        );
        let err = e("policy = \"priority\"", "policy = \"fair\"");
        assert!(err.contains("arbiter.policy"), "{err}");
        let err = e("name = \"site\"", "name = \"a site\"");
        assert!(err.contains("arbiter.name"), "{err}");
        let err = e("name = \"travel\"", "name = \"boom\"");
        assert!(
            err.contains("consumer[1].name") && err.contains("twice"),
            "{err}"
        );
        let err = e("travel.csv", "missing.csv");
        assert!(
            err.contains("consumer[1].profile") && err.contains("missing.csv"),
            "{err}"
        );
        let err = e("priority = 1\n", "priority = 1\nspeed = 2\n");
        assert!(err.contains("speed"), "{err}");
        let err = e("[arbiter]", "[other]\n[arbiter]");
        assert!(err.contains("other"), "{err}");
        let err = e("supply_lpm = 120", "supply_lpm = 120\ntimeout_ms = 1");
        assert!(err.contains("arbiter.timeout_ms"), "{err}");
    }
}
