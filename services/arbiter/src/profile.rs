//! A consumer without a flow stage: a demand profile over time (travel
//! motors, a hammer, a rotator), read from a CSV of `t_s,lpm` rows,
//! linearly interpolated and held outside its span (as `[pump]
//! limit_schedule` is). The arbiter is its controller: it draws
//! `min(demand, grant)`, and its grant is in force at once.

use flowbound_model::schedule::PumpSchedule;
use thiserror::Error;

use crate::{Grant, Report};

/// Why a profile file was refused; every variant names the file.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ProfileError {
    /// The file could not be read.
    #[error("{file}: cannot read: {problem}")]
    Read {
        /// The file.
        file: String,
        /// The I/O error.
        problem: String,
    },
    /// A line that is not `t_s,lpm` with finite numbers, times strictly
    /// increasing and flows ≥ 0.
    #[error("{file}:{line}: {problem}")]
    Line {
        /// The file.
        file: String,
        /// Its line, from 1.
        line: usize,
        /// What is wrong.
        problem: String,
    },
    /// No data row.
    #[error("{file}: no `t_s,lpm` row")]
    Empty {
        /// The file.
        file: String,
    },
}

/// A demand profile and what it was last granted.
#[derive(Debug, Clone)]
pub struct Profile {
    demand: PumpSchedule,
    granted: Grant,
}

impl Profile {
    /// The profile of `[t_s, lpm]` points (strictly increasing times).
    pub fn from_points_lpm(points: &[[f64; 2]]) -> Self {
        Profile {
            demand: PumpSchedule::from_points_lpm(points),
            granted: Grant::default(),
        }
    }

    /// Reads a CSV of `t_s,lpm` (a header line of those names first, `#`
    /// comments and blank lines skipped).
    pub fn read(path: &std::path::Path) -> Result<Self, ProfileError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ProfileError::Read {
            file: file.clone(),
            problem: e.to_string(),
        })?;
        Ok(Profile::from_points_lpm(&parse(&text, &file)?))
    }

    /// The flow demanded at `t_s`, m³/s.
    pub fn demand_m3s(&self, t_s: f64) -> f64 {
        self.demand.at(t_s)
    }

    /// The report for the period at `t_s`: what it demands, and the grant
    /// it enforces (its last: in force at once).
    pub fn report(&self, t_s: f64) -> Report {
        Report {
            required_m3s: self.demand_m3s(t_s),
            acked_seq: self.granted.seq,
            // Its grant is in force at once and nowhere else.
            lapse_ns: 0,
        }
    }

    /// Applies the period's grant; returns the flow drawn at `t_s`, m³/s.
    pub fn apply(&mut self, t_s: f64, grant: Grant) -> f64 {
        self.granted = grant;
        self.demand_m3s(t_s).min(grant.limit_m3s)
    }
}

/// The `[t_s, lpm]` points of a profile CSV's text.
pub fn parse(text: &str, file: &str) -> Result<Vec<[f64; 2]>, ProfileError> {
    let bad = |line: usize, problem: String| ProfileError::Line {
        file: file.to_string(),
        line,
        problem,
    };
    let mut points: Vec<[f64; 2]> = Vec::new();
    let mut header = false;
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        if !header {
            if cols != ["t_s", "lpm"] {
                return Err(bad(
                    n + 1,
                    format!("header must be `t_s,lpm`, got `{line}`"),
                ));
            }
            header = true;
            continue;
        }
        let [t, lpm] = cols[..] else {
            return Err(bad(n + 1, format!("needs 2 columns, got {}", cols.len())));
        };
        let num = |s: &str, what: &str| -> Result<f64, ProfileError> {
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(bad(n + 1, format!("{what} `{s}` is not a finite number"))),
            }
        };
        let (t, lpm) = (num(t, "t_s")?, num(lpm, "lpm")?);
        if lpm < 0.0 {
            return Err(bad(n + 1, format!("lpm must be ≥ 0, got {lpm}")));
        }
        if let Some(last) = points.last()
            && t <= last[0]
        {
            return Err(bad(
                n + 1,
                format!("t_s must increase strictly ({t} after {})", last[0]),
            ));
        }
        points.push([t, lpm]);
    }
    if points.is_empty() {
        return Err(ProfileError::Empty {
            file: file.to_string(),
        });
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowbound_model::units::lpm_to_m3s;

    #[test]
    fn parses_interpolates_and_draws_at_most_the_grant() {
        let pts = parse("# travel\nt_s,lpm\n0,0\n2,60\n\n5,60\n", "t.csv").unwrap();
        assert_eq!(pts, vec![[0.0, 0.0], [2.0, 60.0], [5.0, 60.0]]);
        let mut p = Profile::from_points_lpm(&pts);
        assert!((p.demand_m3s(1.0) - lpm_to_m3s(30.0)).abs() < 1e-15);
        assert_eq!(p.demand_m3s(9.0), lpm_to_m3s(60.0));
        assert_eq!(p.report(1.0).acked_seq, 0);
        let grant = |seq| Grant {
            limit_m3s: lpm_to_m3s(20.0),
            seq,
        };
        assert_eq!(p.apply(3.0, grant(4)), lpm_to_m3s(20.0));
        assert_eq!(p.report(3.0).acked_seq, 4);
        assert_eq!(p.apply(0.0, grant(5)), 0.0);
    }

    #[test]
    fn bad_files_name_the_line_and_the_problem() {
        let e = |t: &str| parse(t, "p.csv").unwrap_err().to_string();
        assert_eq!(e("t,q\n"), "p.csv:1: header must be `t_s,lpm`, got `t,q`");
        assert_eq!(e("t_s,lpm\n0,1,2\n"), "p.csv:2: needs 2 columns, got 3");
        assert_eq!(
            e("t_s,lpm\n0,NaN\n"),
            "p.csv:2: lpm `NaN` is not a finite number"
        );
        assert_eq!(e("t_s,lpm\n0,-1\n"), "p.csv:2: lpm must be ≥ 0, got -1");
        assert_eq!(
            e("t_s,lpm\n1,1\n1,2\n"),
            "p.csv:3: t_s must increase strictly (1 after 1)"
        );
        assert_eq!(e("t_s,lpm\n"), "p.csv: no `t_s,lpm` row");
        let missing = Profile::read(std::path::Path::new("/nonexistent/p.csv")).unwrap_err();
        assert!(
            missing
                .to_string()
                .starts_with("/nonexistent/p.csv: cannot read")
        );
    }
}
