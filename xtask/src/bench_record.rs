//! The figures of `cargo xtask bench`: a sample's median and range, one
//! line of output, and the peer figure beside it.

use serde::Serialize;

/// Median, min and max of samples.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Summary {
    /// Median.
    pub median: f64,
    /// Minimum.
    pub min: f64,
    /// Maximum.
    pub max: f64,
}

impl Summary {
    /// Summary of a non-empty sample.
    pub fn of(samples: &[f64]) -> Self {
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            0.5 * (s[n / 2 - 1] + s[n / 2])
        };
        Self {
            median,
            min: s[0],
            max: s[n - 1],
        }
    }
}

impl Summary {
    /// A single figure (median, min and max alike).
    pub fn single(v: f64) -> Self {
        Self {
            median: v,
            min: v,
            max: v,
        }
    }
}

/// One line of the bench output.
#[derive(Clone, Debug, Serialize)]
pub struct Record {
    /// Group.
    pub bench: String,
    /// Case.
    pub case: String,
    /// Threads used.
    pub threads: usize,
    /// Unit of the figures.
    pub figure: String,
    /// Our figures.
    #[serde(flatten)]
    pub summary: Summary,
    /// The peer's median on the same case and machine kind, if known.
    pub peer: Option<Peer>,
}

impl Record {
    /// A line of group `bench`.
    pub fn new(
        bench: &str,
        case: String,
        threads: usize,
        figure: &str,
        summary: Summary,
        peer: Option<Peer>,
    ) -> Self {
        Self {
            bench: bench.into(),
            case,
            threads,
            figure: figure.into(),
            summary,
            peer,
        }
    }
}

/// A peer figure.
#[derive(Clone, Debug, Serialize)]
pub struct Peer {
    /// Tool.
    pub tool: &'static str,
    /// Its median, same unit.
    pub median: f64,
    /// How many times faster we are (peer time / our time, or our rate / peer rate).
    pub speedup: f64,
    /// The speed-up of each round, when the peer was timed in rounds
    /// alternating with ours (`bench_live`); empty otherwise.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub rounds: Vec<f64>,
    /// Each round's two medians, ours then the peer's, of which `rounds`
    /// are the ratios: they show which side a slow round's time moved.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub round_medians: Vec<[f64; 2]>,
    /// The geometric mean of `rounds` (none without rounds): each round
    /// times both sides within seconds, so a drift of the machine between
    /// rounds cancels in its ratio. `speedup` pools every round's samples,
    /// and where a fast phase gave one side more samples than the other
    /// it leans toward that phase.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub paired: Option<f64>,
    /// The first quartile, median and third quartile of `rounds` (none
    /// without rounds): a round in which the machine's phase changed
    /// between the two sides moves the mean but hardly the median.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub round_quartiles: Option<[f64; 3]>,
}

impl Peer {
    /// A peer's figure, not timed in rounds, and our speed-up over it.
    pub fn single(tool: &'static str, median: f64, speedup: f64) -> Self {
        Self {
            tool,
            median,
            speedup,
            rounds: Vec::new(),
            round_medians: Vec::new(),
            paired: None,
            round_quartiles: None,
        }
    }

    /// A peer's time beside ours (`speedup` = peer / ours).
    pub fn of_time(tool: &'static str, peer_ms: f64, our_ms: f64) -> Self {
        Self::single(tool, peer_ms, peer_ms / our_ms)
    }

    /// The quartiles of per-round speed-ups, interpolated between order
    /// statistics as NumPy's default `quantile` does (none for no rounds).
    pub fn quartiles_of(rounds: &[f64]) -> Option<[f64; 3]> {
        if rounds.is_empty() {
            return None;
        }
        let mut s = rounds.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| {
            let h = q * (s.len() - 1) as f64;
            let (lo, frac) = (h.floor() as usize, h - h.floor());
            let hi = (lo + 1).min(s.len() - 1);
            s[lo] + frac * (s[hi] - s[lo])
        };
        Some([at(0.25), at(0.5), at(0.75)])
    }

    /// The geometric mean of per-round speed-ups (none for no rounds).
    pub fn paired_of(rounds: &[f64]) -> Option<f64> {
        (!rounds.is_empty())
            .then(|| (rounds.iter().map(|r| r.ln()).sum::<f64>() / rounds.len() as f64).exp())
    }
}

/// Reads a peer's figures: one JSON object per line (blank lines skipped),
/// each a `T` whose `median` (ms, named `field`) is a positive number.
///
/// # Errors
/// An unreadable file, or a line that is not such an object (the error
/// names the file, the line and, for a bad median, the field).
pub fn read_peer_lines<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    what: &str,
    field: &str,
    median: impl Fn(&T) -> f64,
) -> anyhow::Result<Vec<T>> {
    use anyhow::Context;
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let p: T = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not {what}", path.display(), i + 1))?;
        let m = median(&p);
        if !(m.is_finite() && m > 0.0) {
            anyhow::bail!(
                "{} line {}: field {field} must be a positive number of ms, got {m}",
                path.display(),
                i + 1,
            );
        }
        out.push(p);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::Peer;

    /// Against `numpy.quantile(r, [0.25, 0.5, 0.75])` (NumPy 2, its default
    /// linear method), computed once by hand in that Python.
    #[test]
    fn round_quartiles_are_numpy_s() {
        assert_eq!(
            Peer::quartiles_of(&[1.0, 2.0, 3.0, 4.0]),
            Some([1.75, 2.5, 3.25])
        );
        assert_eq!(
            Peer::quartiles_of(&[5.0, 1.0, 3.0, 2.0, 4.0]),
            Some([2.0, 3.0, 4.0])
        );
        assert_eq!(
            Peer::quartiles_of(&[2.0, 9.0, 4.5]),
            Some([3.25, 4.5, 6.75])
        );
        assert_eq!(Peer::quartiles_of(&[7.0]), Some([7.0; 3]));
        assert_eq!(Peer::quartiles_of(&[]), None);
    }
}
