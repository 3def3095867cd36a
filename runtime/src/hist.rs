//! Latency histograms (hdrhistogram, nanoseconds): recorded in the loop
//! without allocation, summarized as percentiles and saved in the
//! HdrHistogram interval-log format that HdrHistogram's own tools read.

use std::io::Write;
use std::path::Path;

use hdrhistogram::Histogram;
use hdrhistogram::serialization::interval_log::{
    IntervalLogIterator, IntervalLogWriterBuilder, LogEntry, Tag,
};
use hdrhistogram::serialization::{Deserializer, V2Serializer};

/// Longest latency tracked, ns (10 s); longer values are clamped to it.
pub const MAX_NS: u64 = 10_000_000_000;

/// A latency histogram with a fixed range: recording never allocates.
pub struct LatencyHistogram {
    /// Name; the file is `<name>.hlog`.
    pub name: &'static str,
    hist: Histogram<u64>,
    start_unix_s: f64,
}

pub use flowbound_rundir::HistogramSummary;

impl LatencyHistogram {
    /// An empty histogram, 3 significant digits, 1 ns … 10 s.
    pub fn new(name: &'static str) -> Self {
        let mut hist = Histogram::new_with_bounds(1, MAX_NS, 3).expect("valid bounds");
        hist.auto(false);
        let start_unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        LatencyHistogram {
            name,
            hist,
            start_unix_s,
        }
    }

    /// Records one value, ns (clamped to `[1, MAX_NS]`). Allocation-free.
    #[inline]
    pub fn record(&mut self, ns: u64) {
        let _ = self.hist.record(ns.clamp(1, MAX_NS));
    }

    /// The percentiles.
    pub fn summary(&self) -> HistogramSummary {
        let h = &self.hist;
        HistogramSummary {
            count: h.len(),
            p50_ns: h.value_at_quantile(0.5),
            p90_ns: h.value_at_quantile(0.9),
            p99_ns: h.value_at_quantile(0.99),
            p999_ns: h.value_at_quantile(0.999),
            max_ns: h.max(),
        }
    }

    /// Writes `dir/<name>.hlog`: one interval covering the whole run.
    pub fn write_hlog(&self, dir: &Path, duration_s: f64) -> std::io::Result<()> {
        let path = dir.join(format!("{}.hlog", self.name));
        let mut buf = Vec::new();
        let mut serializer = V2Serializer::new();
        {
            let mut writer = IntervalLogWriterBuilder::new()
                .add_comment(&format!("flowbound histogram {} (values in ns)", self.name))
                .with_start_time(
                    std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(self.start_unix_s),
                )
                .with_base_time(
                    std::time::UNIX_EPOCH + std::time::Duration::from_secs_f64(self.start_unix_s),
                )
                .begin_log_with(&mut buf, &mut serializer)?;
            writer
                .write_histogram(
                    &self.hist,
                    std::time::Duration::ZERO,
                    std::time::Duration::from_secs_f64(duration_s.max(0.0)),
                    Tag::new(self.name),
                )
                .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
        }
        let mut f = std::fs::File::create(&path)?;
        f.write_all(&buf)
    }
}

/// Why an `.hlog` file could not be read back.
#[derive(Debug, thiserror::Error)]
pub enum HlogError {
    /// The file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A line is not an interval-log entry, or its histogram does not decode.
    #[error("{}: {what}", path.display())]
    Format {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        what: String,
    },
}

/// Reads every histogram of an interval log written by
/// [`LatencyHistogram::write_hlog`] (or any V2 `.hlog` of HdrHistogram's
/// tools): the intervals' histograms summed, values in ns.
pub fn read_hlog(path: &Path) -> Result<Histogram<u64>, HlogError> {
    let format = |what: String| HlogError::Format {
        path: path.to_path_buf(),
        what,
    };
    let text = std::fs::read(path).map_err(|source| HlogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut total: Option<Histogram<u64>> = None;
    for entry in IntervalLogIterator::new(&text) {
        let entry = entry.map_err(|e| format(format!("not an interval log ({e:?})")))?;
        let LogEntry::Interval(interval) = entry else {
            continue;
        };
        let bytes = base64_decode(interval.encoded_histogram())
            .ok_or_else(|| format("an interval's histogram is not base64".into()))?;
        let h: Histogram<u64> = Deserializer::new()
            .deserialize(&mut &bytes[..])
            .map_err(|e| format(format!("an interval's histogram does not decode ({e:?})")))?;
        match &mut total {
            None => total = Some(h),
            Some(t) => t
                .add(&h)
                .map_err(|e| format(format!("intervals of different ranges ({e:?})")))?,
        }
    }
    total.ok_or_else(|| format("no histogram interval in the file".into()))
}

/// Standard base64 (with or without padding); `None` on any other byte.
fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    let (mut acc, mut bits) = (0u32, 0);
    for c in s.bytes().filter(|&c| c != b'=') {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        };
        acc = (acc << 6) | u32::from(v);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn percentiles_and_hlog_round_trip() {
        let mut h = LatencyHistogram::new("test_latency");
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        h.record(0);
        h.record(u64::MAX);
        let s = h.summary();
        assert_eq!(s.count, 1002);
        assert!((s.p50_ns as f64 - 500_000.0).abs() < 1000.0);
        assert!(s.max_ns >= MAX_NS - MAX_NS / 1000);
        let dir = std::env::temp_dir().join(format!("flowbound-hist-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        h.write_hlog(&dir, 1.5).unwrap();
        let back = read_hlog(&dir.join("test_latency.hlog")).unwrap();
        assert_eq!(back.len(), 1002);
        assert_eq!(back.value_at_quantile(0.5), h.hist.value_at_quantile(0.5));
        assert_eq!(back.max(), h.hist.max());
        std::fs::write(dir.join("bad.hlog"), "Tag=x,0.0,1.0,0.0,HISTFAKE!!\n").unwrap();
        assert!(matches!(
            read_hlog(&dir.join("bad.hlog")),
            Err(HlogError::Format { .. })
        ));
        assert!(matches!(
            read_hlog(&dir.join("missing.hlog")),
            Err(HlogError::Io { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
