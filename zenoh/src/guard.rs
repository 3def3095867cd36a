//! The remote-input guard. Nothing from the network reaches the stack
//! without passing it: a payload is parsed strictly, checked (finite, not
//! negative, not above the configured pump limit), then rate-limited; each
//! message ends up counted exactly once, as accepted or under the first
//! check it failed.
//!
//! A remote operator station's stick samples pass the same way: strict
//! form, every deflection finite and in −1…1, the station's sequence
//! number above every one accepted before (a stale, duplicated or
//! reordered sample is dropped: the stick never goes back in time), and a
//! rate limit of their own. What the guard cannot see — a station gone
//! silent — the operator's timeout on the clock stops.
//!
//! It lowers nothing itself: the flow stage enforces the smaller of the
//! configured schedule and the live limit, so an accepted remote limit can
//! only ever lower the supply, never raise it.

use serde::Deserialize;

/// Largest payload looked at, bytes; anything longer is malformed.
pub const MAX_PAYLOAD: usize = 1024;

/// Why a remote message was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Not the documented JSON (or too long, or unknown fields).
    Malformed,
    /// A limit that is NaN or infinite.
    NonFinite,
    /// A negative limit.
    Negative,
    /// A limit above the configured pump limit (it could not lower anything;
    /// a sender asking for more flow than configured is confused or hostile).
    AbovePumpLimit,
    /// Valid, but more messages than `[zenoh] max_input_rate_hz` (a stick:
    /// `max_stick_rate_hz`) allows.
    RateLimited,
    /// A stick deflection outside −1…1.
    OutOfRange,
    /// A stick sample whose sequence number is not above every one
    /// accepted before.
    OutOfSequence,
}

pub use flowbound_rundir::InputCounts;

/// Counts a dropped message under its reason.
fn count(counts: &mut InputCounts, r: Rejection) {
    *match r {
        Rejection::Malformed => &mut counts.malformed,
        Rejection::NonFinite => &mut counts.non_finite,
        Rejection::Negative => &mut counts.negative,
        Rejection::AbovePumpLimit => &mut counts.above_pump_limit,
        Rejection::RateLimited => &mut counts.rate_limited,
        Rejection::OutOfRange => &mut counts.out_of_range,
        Rejection::OutOfSequence => &mut counts.out_of_sequence,
    } += 1;
}

/// A token bucket: `rate_hz` messages a second, bursts of up to one
/// second's worth (at least one).
#[derive(Debug, Clone)]
pub struct RateLimiter {
    rate_hz: f64,
    capacity: f64,
    tokens: f64,
    last_ns: Option<u64>,
}

impl RateLimiter {
    /// A full bucket.
    pub fn new(rate_hz: f64) -> Self {
        let capacity = rate_hz.max(1.0);
        RateLimiter {
            rate_hz,
            capacity,
            tokens: capacity,
            last_ns: None,
        }
    }

    /// Takes a token at `now_ns` if there is one.
    pub fn allow(&mut self, now_ns: u64) -> bool {
        if let Some(last) = self.last_ns {
            let dt_s = now_ns.saturating_sub(last) as f64 * 1e-9;
            self.tokens = (self.tokens + dt_s * self.rate_hz).min(self.capacity);
        }
        self.last_ns = Some(now_ns);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// A number, or the recording's spelling of a non-finite one.
#[derive(Deserialize)]
#[serde(untagged)]
enum Number {
    Finite(f64),
    Text(String),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LimitPayload {
    limit_lpm: Number,
    #[serde(default)]
    #[allow(dead_code)]
    source: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StopPayload {
    #[serde(default)]
    reason: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StickPayload {
    seq: u64,
    t_s: Number,
    axes: [Number; 4],
    enable: bool,
}

/// A remote station's stick sample as the guard accepted it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RemoteStick {
    /// The station's sequence number.
    pub seq: u64,
    /// The station's clock when it sent the sample, s.
    pub t_s: f64,
    /// Deflection per axis (x, y, z, tool), −1…1.
    pub axes: [f64; 4],
    /// The enable (deadman) is held.
    pub enable: bool,
}

/// A number of a payload, finite or why not.
fn finite_number(n: Number) -> Result<f64, Rejection> {
    let v = match n {
        Number::Finite(v) => v,
        Number::Text(t) => match t.as_str() {
            "NaN" | "Infinity" | "-Infinity" => return Err(Rejection::NonFinite),
            _ => return Err(Rejection::Malformed),
        },
    };
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Rejection::NonFinite)
    }
}

/// Parses an `operator_stick` payload, checking its form and values (not
/// the sequence or the rate).
pub fn parse_stick(payload: &[u8]) -> Result<RemoteStick, Rejection> {
    object_sized(payload)?;
    let p: StickPayload = serde_json::from_slice(payload).map_err(|_| Rejection::Malformed)?;
    let t_s = finite_number(p.t_s)?;
    let mut axes = [0.0; 4];
    for (a, n) in axes.iter_mut().zip(p.axes) {
        *a = finite_number(n)?;
    }
    if axes.iter().any(|a| !(-1.0..=1.0).contains(a)) {
        return Err(Rejection::OutOfRange);
    }
    Ok(RemoteStick {
        seq: p.seq,
        t_s,
        axes,
        enable: p.enable,
    })
}

/// Whether `payload` is at most [`MAX_PAYLOAD`] bytes of a JSON object.
/// (serde would also read a struct from an array: `[60]` is no limit.)
fn object_sized(payload: &[u8]) -> Result<(), Rejection> {
    let first = payload.iter().find(|b| !b.is_ascii_whitespace());
    if payload.len() > MAX_PAYLOAD || first != Some(&b'{') {
        return Err(Rejection::Malformed);
    }
    Ok(())
}

/// Parses a `supply_limit` payload into l/min, checking only its form and
/// value (not the pump limit or the rate).
pub fn parse_limit_lpm(payload: &[u8]) -> Result<f64, Rejection> {
    object_sized(payload)?;
    let p: LimitPayload = serde_json::from_slice(payload).map_err(|_| Rejection::Malformed)?;
    let v = finite_number(p.limit_lpm)?;
    if v < 0.0 {
        return Err(Rejection::Negative);
    }
    Ok(v)
}

/// Parses a `stop` payload into its reason (if it gave one).
pub fn parse_stop(payload: &[u8]) -> Result<Option<String>, Rejection> {
    object_sized(payload)?;
    let p: StopPayload = serde_json::from_slice(payload).map_err(|_| Rejection::Malformed)?;
    Ok(p.reason)
}

/// The guard: one per bridge, shared by both remote inputs (one rate limit
/// for the two).
#[derive(Debug, Clone)]
pub struct InputGuard {
    max_limit_lpm: f64,
    limiter: RateLimiter,
    stick_limiter: RateLimiter,
    last_stick_seq: Option<u64>,
    counts: InputCounts,
}

/// Stick samples accepted per second unless told otherwise
/// ([`InputGuard::with_stick_rate`]).
pub const DEFAULT_STICK_RATE_HZ: f64 = 200.0;

impl InputGuard {
    /// `max_limit_lpm`: the configured pump limit (its schedule's largest
    /// value); `rate_hz`: `[zenoh] max_input_rate_hz`.
    pub fn new(max_limit_lpm: f64, rate_hz: f64) -> Self {
        InputGuard {
            max_limit_lpm,
            limiter: RateLimiter::new(rate_hz),
            stick_limiter: RateLimiter::new(DEFAULT_STICK_RATE_HZ),
            last_stick_seq: None,
            counts: InputCounts::default(),
        }
    }

    /// The guard with stick samples limited to `rate_hz` (`[zenoh]
    /// max_stick_rate_hz`).
    pub fn with_stick_rate(mut self, rate_hz: f64) -> Self {
        self.stick_limiter = RateLimiter::new(rate_hz);
        self
    }

    /// An `operator_stick` message received at `now_ns`: the sample to
    /// forward, or why it was dropped. Counted either way. The sequence is
    /// checked before the rate, so a stale sample spends no token; only an
    /// accepted one moves the sequence on.
    pub fn stick(&mut self, payload: &[u8], now_ns: u64) -> Result<RemoteStick, Rejection> {
        let r = parse_stick(payload).and_then(|s| {
            if self.last_stick_seq.is_some_and(|last| s.seq <= last) {
                Err(Rejection::OutOfSequence)
            } else if !self.stick_limiter.allow(now_ns) {
                Err(Rejection::RateLimited)
            } else {
                Ok(s)
            }
        });
        match &r {
            Ok(s) => {
                self.last_stick_seq = Some(s.seq);
                self.counts.sticks_accepted += 1;
            }
            Err(e) => count(&mut self.counts, *e),
        }
        r
    }

    /// A `supply_limit` message received at `now_ns`: the limit to forward,
    /// l/min, or why it was dropped. Counted either way.
    pub fn supply_limit(&mut self, payload: &[u8], now_ns: u64) -> Result<f64, Rejection> {
        let r = parse_limit_lpm(payload).and_then(|v| {
            if v > self.max_limit_lpm {
                Err(Rejection::AbovePumpLimit)
            } else if !self.limiter.allow(now_ns) {
                Err(Rejection::RateLimited)
            } else {
                Ok(v)
            }
        });
        match r {
            Ok(_) => self.counts.limits_accepted += 1,
            Err(e) => count(&mut self.counts, e),
        }
        r
    }

    /// A `stop` message received at `now_ns`: its reason, or why it was
    /// dropped. Counted either way.
    pub fn stop(&mut self, payload: &[u8], now_ns: u64) -> Result<Option<String>, Rejection> {
        let r = parse_stop(payload).and_then(|reason| {
            if self.limiter.allow(now_ns) {
                Ok(reason)
            } else {
                Err(Rejection::RateLimited)
            }
        });
        match &r {
            Ok(_) => self.counts.stops_accepted += 1,
            Err(e) => count(&mut self.counts, *e),
        }
        r
    }

    /// The counts so far.
    pub fn counts(&self) -> InputCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn limits_are_parsed_strictly() {
        assert_eq!(parse_limit_lpm(br#"{"limit_lpm": 90}"#), Ok(90.0));
        assert_eq!(
            parse_limit_lpm(br#"{"limit_lpm": 90.5, "source": "site"}"#),
            Ok(90.5)
        );
        for bad in [
            &b""[..],
            b"90",
            b"{}",
            br#"{"limit": 90}"#,
            br#"{"limit_lpm": "ninety"}"#,
            br#"{"limit_lpm": 90, "extra": 1}"#,
            br#"{"limit_lpm": null}"#,
            br#"{"limit_lpm": 1e999}"#,
            b"[90]",
            br#"[90, "site"]"#,
            b"\xff\xfe",
        ] {
            assert_eq!(
                parse_limit_lpm(bad),
                Err(Rejection::Malformed),
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
        for nf in ["NaN", "Infinity", "-Infinity"] {
            let p = format!(r#"{{"limit_lpm": "{nf}"}}"#);
            assert_eq!(parse_limit_lpm(p.as_bytes()), Err(Rejection::NonFinite));
        }
        assert_eq!(
            parse_limit_lpm(br#"{"limit_lpm": -1}"#),
            Err(Rejection::Negative)
        );
        let long = format!(r#"{{"limit_lpm": 90, "source": "{}"}}"#, "x".repeat(2000));
        assert_eq!(parse_limit_lpm(long.as_bytes()), Err(Rejection::Malformed));
        assert_eq!(parse_stop(b"{}"), Ok(None));
        assert_eq!(
            parse_stop(br#"{"reason": "shift end"}"#),
            Ok(Some("shift end".into()))
        );
        assert_eq!(parse_stop(b"stop"), Err(Rejection::Malformed));
        assert_eq!(parse_stop(b"[]"), Err(Rejection::Malformed));
        assert_eq!(parse_stop(br#"{"why": 1}"#), Err(Rejection::Malformed));
    }

    #[test]
    fn guard_counts_every_message_once_and_limits_the_rate() {
        let mut g = InputGuard::new(120.0, 10.0);
        assert_eq!(
            g.supply_limit(br#"{"limit_lpm": 120.5}"#, 0),
            Err(Rejection::AbovePumpLimit)
        );
        assert_eq!(g.supply_limit(br#"{"limit_lpm": 120}"#, 0), Ok(120.0));
        // A burst: one second's worth (10) passes, the rest is dropped.
        let mut ok = 1;
        for i in 0..100 {
            if g.supply_limit(br#"{"limit_lpm": 80}"#, i * MS / 10).is_ok() {
                ok += 1;
            }
        }
        assert_eq!(ok, 10);
        // Refilled at 10/s: about two more after 190 ms, shared with stops.
        assert!(g.stop(b"{}", 200 * MS).is_ok());
        assert!(g.stop(b"{}", 200 * MS).is_ok());
        assert_eq!(g.stop(b"{}", 200 * MS), Err(Rejection::RateLimited));
        // Invalid messages spend no tokens.
        assert_eq!(
            g.supply_limit(b"garbage", 300 * MS),
            Err(Rejection::Malformed)
        );
        assert_eq!(g.supply_limit(br#"{"limit_lpm": 50}"#, 300 * MS), Ok(50.0));
        let c = g.counts();
        assert_eq!(c.received(), 1 + 1 + 100 + 3 + 2);
        assert_eq!(c.limits_accepted, 11);
        assert_eq!(c.stops_accepted, 2);
        assert_eq!(c.above_pump_limit, 1);
        assert_eq!(c.malformed, 1);
        assert_eq!(c.rate_limited, 91 + 1);
    }

    #[test]
    fn stick_samples_are_parsed_strictly_and_must_move_forward() {
        let p = |seq: u64, x: &str, enable: bool| {
            format!(
                r#"{{"seq": {seq}, "t_s": 1.5, "axes": [{x}, 0, -1, 0.25], "enable": {enable}}}"#
            )
        };
        let s = parse_stick(p(1, "0.5", true).as_bytes()).unwrap();
        assert_eq!(s.axes, [0.5, 0.0, -1.0, 0.25]);
        assert!(s.enable && s.seq == 1 && s.t_s == 1.5);
        for bad in [
            br#"{"seq": 1, "t_s": 0, "axes": [0, 0, 0], "enable": true}"#.as_slice(),
            br#"{"seq": 1, "t_s": 0, "axes": [0, 0, 0, 0, 0], "enable": true}"#,
            br#"{"seq": -1, "t_s": 0, "axes": [0, 0, 0, 0], "enable": true}"#,
            br#"{"seq": 1, "t_s": 0, "axes": [0, 0, 0, 0], "enable": 1}"#,
            br#"{"seq": 1, "axes": [0, 0, 0, 0], "enable": true}"#,
            br#"{"seq": 1, "t_s": 0, "axes": [0, 0, 0, 0], "enable": true, "x": 1}"#,
            br#"[1, 0, [0, 0, 0, 0], true]"#,
        ] {
            assert_eq!(
                parse_stick(bad),
                Err(Rejection::Malformed),
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
        assert_eq!(
            parse_stick(p(1, "\"NaN\"", true).as_bytes()),
            Err(Rejection::NonFinite)
        );
        assert_eq!(
            parse_stick(p(1, "1.0001", true).as_bytes()),
            Err(Rejection::OutOfRange)
        );
        let mut g = InputGuard::new(120.0, 10.0).with_stick_rate(50.0);
        assert!(g.stick(p(5, "0", true).as_bytes(), 0).is_ok());
        // Stale, duplicated: dropped, and the sequence stays at 5.
        assert_eq!(
            g.stick(p(5, "0", true).as_bytes(), MS),
            Err(Rejection::OutOfSequence)
        );
        assert_eq!(
            g.stick(p(3, "0", true).as_bytes(), MS),
            Err(Rejection::OutOfSequence)
        );
        assert!(g.stick(p(7, "0", true).as_bytes(), 2 * MS).is_ok());
        // Reordered: 6 after 7 is dropped.
        assert_eq!(
            g.stick(p(6, "0", true).as_bytes(), 3 * MS),
            Err(Rejection::OutOfSequence)
        );
        // Its own rate: 50 a second (48 tokens left), not the limits' 10.
        let ok = (8..108)
            .filter(|&i| g.stick(p(i, "0", true).as_bytes(), 4 * MS).is_ok())
            .count();
        assert_eq!(ok, 48);
        assert_eq!(g.supply_limit(br#"{"limit_lpm": 50}"#, 4 * MS), Ok(50.0));
        let c = g.counts();
        assert_eq!(c.sticks_accepted, 50);
        assert_eq!(c.out_of_sequence, 3);
        assert_eq!(c.rate_limited, 52);
        assert_eq!(c.received(), 2 + 3 + 100 + 1);
    }

    #[test]
    fn rate_limiter_refills_to_its_capacity_only() {
        let mut r = RateLimiter::new(2.0);
        assert!(r.allow(0) && r.allow(0) && !r.allow(0));
        // A long pause refills two tokens, not more.
        assert!(r.allow(10_000 * MS) && r.allow(10_000 * MS) && !r.allow(10_000 * MS));
        let mut slow = RateLimiter::new(0.5);
        assert!(slow.allow(0) && !slow.allow(MS));
        assert!(slow.allow(2_000 * MS));
    }
}
