//! Acting with the option-critic (paper Algorithm 1): the policy over
//! options (greedy argmax of the option values, epsilon-greedy while
//! training with a linear decay), Bernoulli terminations, and turning the
//! intra-option policies' squashed samples into macro-actions: a goal on
//! the map snapped to the nearest frontier cell, or an angle of at most a
//! full turn.

use mapping::{Layer, MapState};
use nn::Rng;
use serde::{Deserialize, Serialize};

/// Option 0: navigate to a frontier.
pub const NAVIGATE: usize = 0;
/// Option 1: look around.
pub const LOOK: usize = 1;

/// Epsilon of the epsilon-greedy policy over options, decayed linearly
/// with the number of decision points of training: the macro-steps, at
/// the end of each of which Algorithm 1 evaluates the termination (and,
/// when it terminates, chooses). Counting only the choices starves the
/// decay once the policy learns long options: with beta(navigate) near
/// 0.01, 750 training episodes made about 7 600 choices, so epsilon stayed
/// near 0.7 and the option values learnt were those of an almost random
/// policy over options, whose greedy version then looked around forever
/// (`docs/results.md`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpsilonSchedule {
    /// Epsilon at the first decision.
    pub start: f32,
    /// Epsilon after `decay_decisions` and from then on.
    pub end: f32,
    /// Decision points (macro-steps, summed over the environments) over
    /// which it decays.
    pub decay_decisions: u64,
}

impl Default for EpsilonSchedule {
    /// 1.0 to 0.1 over 20 000 decision points (the public
    /// re-implementation's schedule; about 200 of the 750 training
    /// episodes here).
    fn default() -> Self {
        EpsilonSchedule {
            start: 1.0,
            end: 0.1,
            decay_decisions: 20_000,
        }
    }
}

impl EpsilonSchedule {
    /// Epsilon after `n` decision points.
    pub fn at(&self, n: u64) -> f32 {
        if self.decay_decisions == 0 || n >= self.decay_decisions {
            return self.end;
        }
        let f = n as f32 / self.decay_decisions as f32;
        self.start + (self.end - self.start) * f
    }
}

/// The policy over options: with probability `epsilon` a uniformly random
/// allowed option, else the allowed option of highest value (the first on
/// ties). `allowed[LOOK] = false` is the `disabled` ablation.
///
/// # Panics
/// No option allowed.
pub fn choose_option(values: [f32; 2], allowed: [bool; 2], epsilon: f32, rng: &mut Rng) -> usize {
    let opts: Vec<usize> = (0..2).filter(|&w| allowed[w]).collect();
    assert!(!opts.is_empty(), "no option allowed");
    if epsilon > 0.0 && rng.uniform() < epsilon {
        return opts[rng.below(opts.len())];
    }
    opts.iter().copied().fold(
        opts[0],
        |best, w| if values[w] > values[best] { w } else { best },
    )
}

/// Whether the current option ends: Bernoulli(`beta`).
pub fn terminates(beta: f32, rng: &mut Rng) -> bool {
    rng.uniform() < beta
}

/// A pre-squash sample `u = mean + exp(log_std) z`, `z ~ N(0, 1)`, and its
/// squashed value `tanh(u)`; `deterministic` takes `z = 0` (evaluation).
pub fn sample_squashed(
    mean: &[f32],
    log_std: &[f32],
    deterministic: bool,
    rng: &mut Rng,
) -> (Vec<f32>, Vec<f32>) {
    let u: Vec<f32> = mean
        .iter()
        .zip(log_std)
        .map(|(&m, &s)| {
            if deterministic {
                m
            } else {
                m + s.exp() * rng.normal()
            }
        })
        .collect();
    let a = u.iter().map(|v| v.tanh()).collect();
    (u, a)
}

/// The map cell of a squashed goal `a` in `[-1, 1]^2` (row, column) on an
/// `rows x cols` map: -1 the first cell, +1 the last.
pub fn goal_cell(a: [f32; 2], rows: usize, cols: usize) -> (usize, usize) {
    let to = |v: f32, n: usize| {
        let f = ((v.clamp(-1.0, 1.0) + 1.0) * 0.5 * (n.saturating_sub(1)) as f32).round();
        (f as usize).min(n.saturating_sub(1))
    };
    (to(a[0], rows), to(a[1], cols))
}

/// The frontier cell nearest to `cell` (Euclidean; the frontier layer
/// already leaves blacklisted cells out), the first in row-major order on
/// ties; `None` when there is no frontier.
pub fn snap_to_frontier(map: &MapState, cell: (usize, usize)) -> Option<(usize, usize)> {
    let (r0, c0) = (cell.0 as i64, cell.1 as i64);
    map.layer(Layer::Frontier)
        .iter_ones()
        .min_by_key(|&(r, c)| {
            let (dr, dc) = (r as i64 - r0, c as i64 - c0);
            (dr * dr + dc * dc, r, c)
        })
}

/// The look-around angle of a squashed sample in `[-1, 1]`, radians
/// (positive = left): linear in it, reaching a full turn either way at
/// `|a| = full_at` ([`crate::oc::NetConfig::look_full_at`]) and held there.
pub fn look_angle(a: f32, full_at: f32) -> f32 {
    (a / full_at).clamp(-1.0, 1.0) * std::f32::consts::TAU
}

/// A category drawn from the softmax of `logits` (its most probable one,
/// the first on ties, when `deterministic`), with its log-probability.
///
/// # Panics
/// Empty `logits` (a programming error).
pub fn sample_categorical(logits: &[f32], deterministic: bool, rng: &mut Rng) -> (usize, f32) {
    assert!(!logits.is_empty(), "no categories");
    let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = logits.iter().map(|&l| (l - top).exp()).sum();
    let log_z = top + z.ln();
    let k = if deterministic {
        logits
            .iter()
            .enumerate()
            .fold(0, |best, (i, &l)| if l > logits[best] { i } else { best })
    } else {
        let u = rng.uniform() * z;
        let mut acc = 0.0;
        let mut pick = logits.len() - 1;
        for (i, &l) in logits.iter().enumerate() {
            acc += (l - top).exp();
            if u < acc {
                pick = i;
                break;
            }
        }
        pick
    };
    (k, logits[k] - log_z)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn categorical_samples_follow_the_softmax_and_report_its_log_probability() {
        let logits = [0.5f32, -1.0, 2.0];
        let z: f32 = logits.iter().map(|l| l.exp()).sum();
        let p: Vec<f32> = logits.iter().map(|l| l.exp() / z).collect();
        let mut rng = Rng::new(3);
        let mut counts = [0usize; 3];
        let n = 20_000;
        for _ in 0..n {
            let (k, lp) = sample_categorical(&logits, false, &mut rng);
            assert!((lp - p[k].ln()).abs() < 1e-5, "log-probability of {k}");
            counts[k] += 1;
        }
        for k in 0..3 {
            let f = counts[k] as f32 / n as f32;
            // Four standard deviations of a binomial frequency.
            let sd = (p[k] * (1.0 - p[k]) / n as f32).sqrt();
            assert!((f - p[k]).abs() < 4.0 * sd, "category {k}: {f} vs {}", p[k]);
        }
        let (k, lp) = sample_categorical(&logits, true, &mut rng);
        assert_eq!(k, 2);
        assert!((lp - p[2].ln()).abs() < 1e-5);
        // Large logits do not overflow (f32 resolution at 1000 is 6e-5).
        let (k, lp) = sample_categorical(&[1000.0, 0.0, 1000.0], true, &mut rng);
        assert_eq!(k, 0);
        assert!((lp - 0.5f32.ln()).abs() < 2e-4, "{lp}");
    }

    #[test]
    fn epsilon_decays_linearly_then_stays() {
        let e = EpsilonSchedule::default();
        assert_eq!(e.at(0), 1.0);
        assert!((e.at(10_000) - 0.55).abs() < 1e-6);
        assert_eq!(e.at(20_000), 0.1);
        assert_eq!(e.at(1 << 40), 0.1);
    }

    #[test]
    fn greedy_and_epsilon_choices() {
        let mut rng = Rng::new(4);
        assert_eq!(choose_option([0.1, 0.3], [true, true], 0.0, &mut rng), LOOK);
        assert_eq!(
            choose_option([0.3, 0.3], [true, true], 0.0, &mut rng),
            NAVIGATE
        );
        // The ablation never looks around, even when it is worth more.
        assert_eq!(
            choose_option([0.1, 0.9], [true, false], 0.0, &mut rng),
            NAVIGATE
        );
        assert!(
            (0..200).all(|_| choose_option([0.1, 0.9], [true, false], 1.0, &mut rng) == NAVIGATE)
        );
        // epsilon = 1: about half each.
        let looks = (0..2000)
            .filter(|_| choose_option([5.0, 0.0], [true, true], 1.0, &mut rng) == LOOK)
            .count();
        assert!((800..1200).contains(&looks), "{looks}");
    }

    #[test]
    fn terminations_follow_beta() {
        let mut rng = Rng::new(5);
        assert!((0..100).all(|_| !terminates(0.0, &mut rng)));
        assert!((0..100).all(|_| terminates(1.0, &mut rng)));
        let n = (0..4000).filter(|_| terminates(0.25, &mut rng)).count();
        assert!((850..1150).contains(&n), "{n}");
    }

    #[test]
    fn goals_map_to_cells_and_snap_to_the_nearest_frontier() {
        assert_eq!(goal_cell([-1.0, 1.0], 512, 512), (0, 511));
        assert_eq!(goal_cell([0.0, 0.0], 513, 513), (256, 256));
        assert_eq!(goal_cell([7.0, -7.0], 10, 10), (9, 0));
        let cfg = mapping::MapConfig {
            size: 64,
            ..mapping::MapConfig::default()
        };
        let mut map = MapState::new(cfg, 0.0, 0.0).unwrap();
        assert_eq!(snap_to_frontier(&map, (10, 10)), None);
        for (r, c) in [(5, 40), (30, 12), (31, 12)] {
            map.layer_mut(Layer::Frontier).set(r, c);
        }
        assert_eq!(snap_to_frontier(&map, (28, 10)), Some((30, 12)));
        assert_eq!(snap_to_frontier(&map, (0, 63)), Some((5, 40)));
        let tau = std::f32::consts::TAU;
        assert!((look_angle(-1.0, 1.0) + tau).abs() < 1e-6);
        assert!((look_angle(0.25, 1.0) - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        // With the default 0.8 a full turn takes a pre-squash value of
        // atanh(0.8) = 1.1, where tanh still has slope 0.36, not 1 (which
        // tanh reaches only at infinity in float32's 1 - 6e-8).
        let full_at = crate::oc::NetConfig::default().look_full_at;
        assert_eq!(look_angle(1.1f32.tanh(), full_at), tau);
        assert_eq!(look_angle(-3.0f32.tanh(), full_at), -tau);
        assert!((look_angle(0.2, full_at) - tau / 4.0).abs() < 1e-6);
        assert!(
            look_angle(8.0f32.tanh(), 1.0) < tau,
            "1 is out of reach before"
        );
    }

    #[test]
    fn deterministic_samples_are_the_squashed_mean() {
        let mut rng = Rng::new(6);
        let (u, a) = sample_squashed(&[0.5, -2.0], &[0.0, 0.0], true, &mut rng);
        assert_eq!(u, vec![0.5, -2.0]);
        assert!((a[0] - 0.5f32.tanh()).abs() < 1e-7 && (a[1] - (-2.0f32).tanh()).abs() < 1e-7);
    }
}
