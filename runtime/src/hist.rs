//! Latency histograms (hdrhistogram, nanoseconds): recorded in the loop
//! without allocation, summarized as percentiles and saved in the
//! HdrHistogram interval-log format that HdrHistogram's own tools read.

use std::io::Write;
use std::path::Path;

use hdrhistogram::Histogram;
use hdrhistogram::serialization::V2Serializer;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use serde::{Deserialize, Serialize};

/// Longest latency tracked, ns (10 s); longer values are clamped to it.
pub const MAX_NS: u64 = 10_000_000_000;

/// A latency histogram with a fixed range: recording never allocates.
pub struct LatencyHistogram {
    /// Name; the file is `<name>.hlog`.
    pub name: &'static str,
    hist: Histogram<u64>,
    start_unix_s: f64,
}

/// Percentiles of one histogram, as in `report.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HistogramSummary {
    /// Samples.
    pub count: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 90th percentile, ns.
    pub p90_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Largest, ns.
    pub max_ns: u64,
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use hdrhistogram::serialization::Deserializer;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};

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
        let text = std::fs::read(dir.join("test_latency.hlog")).unwrap();
        let mut found = 0;
        for entry in IntervalLogIterator::new(&text) {
            if let Ok(LogEntry::Interval(ilh)) = entry {
                let bytes = base64_decode(ilh.encoded_histogram());
                let back: Histogram<u64> =
                    Deserializer::new().deserialize(&mut &bytes[..]).unwrap();
                assert_eq!(back.len(), 1002);
                assert_eq!(ilh.tag().map(|t| t.as_str()), Some("test_latency"));
                found += 1;
            }
        }
        assert_eq!(found, 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn base64_decode(s: &str) -> Vec<u8> {
        const A: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
        let mut out = Vec::new();
        let (mut acc, mut bits) = (0u32, 0);
        for c in s.bytes().filter(|&c| c != b'=') {
            acc = (acc << 6) | A.iter().position(|&x| x == c).unwrap() as u32;
            bits += 6;
            if bits >= 8 {
                bits -= 8;
                out.push((acc >> bits) as u8);
            }
        }
        out
    }
}
