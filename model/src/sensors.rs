//! Sensor quantization, shared by the plant (which produces raw values) and the
//! sensing stage (which turns them back into SI), so both agree by
//! construction.

use crate::config::SensorsConfig;
use crate::units::bar_to_pa;
use std::f64::consts::PI;

/// An absolute single-turn encoder mapping `[−π, π)` onto `0 … 2^bits − 1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Encoder {
    counts_per_turn: u32,
}

impl Encoder {
    /// An encoder of `bits` resolution.
    pub fn new(bits: u32) -> Self {
        Encoder {
            counts_per_turn: 1 << bits,
        }
    }

    /// One count, rad.
    pub fn resolution_rad(&self) -> f64 {
        2.0 * PI / self.counts_per_turn as f64
    }

    /// The count the encoder reports at angle `q` (nearest count, wrapped).
    pub fn counts(&self, q: f64) -> u32 {
        let n = self.counts_per_turn as f64;
        let c = ((q + PI) / (2.0 * PI) * n).round().rem_euclid(n);
        c as u32 % self.counts_per_turn
    }

    /// The angle a count stands for, rad, in `[−π, π)`.
    pub fn angle(&self, counts: u32) -> f64 {
        (counts % self.counts_per_turn) as f64 * self.resolution_rad() - PI
    }
}

/// A pressure transducer with a linear ADC from 0 to full scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PressureSensor {
    full_scale_pa: f64,
    max_raw: u16,
}

impl PressureSensor {
    /// A transducer of `full_scale_pa` read by a `bits` ADC.
    pub fn new(full_scale_pa: f64, bits: u32) -> Self {
        PressureSensor {
            full_scale_pa,
            max_raw: ((1u32 << bits) - 1) as u16,
        }
    }

    /// Both sensors from the configuration.
    pub fn from_config(c: &SensorsConfig) -> (Encoder, PressureSensor) {
        (
            Encoder::new(c.encoder_bits),
            PressureSensor::new(bar_to_pa(c.pressure_full_scale_bar), c.pressure_bits),
        )
    }

    /// The raw reading at pressure `p_pa` (clamped to the range).
    pub fn raw(&self, p_pa: f64) -> u16 {
        let x = (p_pa / self.full_scale_pa).clamp(0.0, 1.0) * self.max_raw as f64;
        x.round() as u16
    }

    /// The pressure a raw reading stands for, Pa.
    pub fn pressure(&self, raw: u16) -> f64 {
        raw.min(self.max_raw) as f64 / self.max_raw as f64 * self.full_scale_pa
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoder_quantizes_to_half_a_count() {
        let e = Encoder::new(14);
        assert!((e.resolution_rad().to_degrees() - 0.02197).abs() < 1e-5);
        let mut q = -3.0;
        while q < 3.0 {
            let back = e.angle(e.counts(q));
            assert!(
                (back - q).abs() <= e.resolution_rad() / 2.0 + 1e-12,
                "q={q}"
            );
            q += 0.000_37;
        }
        assert!(e.counts(PI - 1e-9) < 16384);
    }

    #[test]
    fn pressure_round_trip_and_clamp() {
        let p = PressureSensor::new(400e5, 12);
        assert_eq!(p.raw(-5.0), 0);
        assert_eq!(p.raw(1e9), 4095);
        let back = p.pressure(p.raw(123.4e5));
        assert!((back - 123.4e5).abs() < 400e5 / 4095.0);
    }
}
