//! Targets and losses, checked on hand-computed numbers in the tests.

use nn::{Graph, NnError, Tensor, Var};

/// One macro-step of a rollout, as the targets need it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// The option taken at `s_t` (0 = navigate to a frontier, 1 = look around).
    pub option: usize,
    /// Reward over the macro-action (coverage increase).
    pub reward: f32,
    /// The episode ended with this macro-step.
    pub done: bool,
    /// The exponent of `gamma` over this macro-step (1 when every
    /// decision is discounted alike; [`crate::oc::Discount`]).
    pub duration: f32,
}

impl Transition {
    /// `gamma` over this macro-step: `gamma^duration` (exactly `gamma`
    /// for a duration of 1).
    pub fn discount(&self, gamma: f32) -> f32 {
        if self.duration == 1.0 {
            gamma
        } else {
            gamma.powf(self.duration)
        }
    }
}

/// The largest of `v` over the options `allowed` permits (the policy over
/// options never picks another, so no other enters a target).
pub fn max_allowed(v: [f32; 2], allowed: [bool; 2]) -> f32 {
    match allowed {
        [true, false] => v[0],
        [false, true] => v[1],
        _ => v[0].max(v[1]),
    }
}

/// `V(s_{t+1}, w_t)`, `max_w V(s_{t+1}, w)` over the allowed options and
/// `beta(s_{t+1}, w_t)` for transition `t`: everything about the state
/// after the macro-action.
fn next(
    values: &[[f32; 2]],
    betas: &[[f32; 2]],
    tr: &Transition,
    t: usize,
    allowed: [bool; 2],
) -> (f32, f32, f32) {
    let v = values[t + 1];
    (
        v[tr.option],
        max_allowed(v, allowed),
        betas[t + 1][tr.option],
    )
}

fn check_lengths(values: &[[f32; 2]], betas: &[[f32; 2]], rollout: &[Transition]) {
    assert_eq!(
        values.len(),
        rollout.len() + 1,
        "values: one per state, T + 1"
    );
    assert_eq!(
        betas.len(),
        rollout.len() + 1,
        "betas: one per state, T + 1"
    );
    assert!(
        rollout.iter().all(|t| t.option < 2),
        "option index out of range"
    );
}

/// The option-value regression target of the paper:
/// `U_t = r_t + gamma ((1 - beta(s', w)) V(s', w) + beta(s', w) max V(s', .))`
/// with `s' = s_{t+1}`, the max over the options `allowed` permits, and
/// `U_t = r_t` when the episode ended; `gamma` is raised to the
/// transition's duration ([`Transition::discount`]).
///
/// # Panics
/// `values` or `betas` not of length `rollout.len() + 1`, or an option
/// index above 1 (programming errors, not user input).
pub fn value_targets(
    values: &[[f32; 2]],
    betas: &[[f32; 2]],
    rollout: &[Transition],
    gamma: f32,
    allowed: [bool; 2],
) -> Vec<f32> {
    check_lengths(values, betas, rollout);
    rollout
        .iter()
        .enumerate()
        .map(|(t, tr)| {
            if tr.done {
                return tr.reward;
            }
            let (vw, vmax, beta) = next(values, betas, tr, t, allowed);
            tr.reward + tr.discount(gamma) * ((1.0 - beta) * vw + beta * vmax)
        })
        .collect()
}

/// The option-value targets as lambda-returns over the rollout:
/// `G_t = r_t + g_t ((1 - lambda) U_{t+1} + lambda G_{t+1})`, where
/// `U_{t+1}` is the one-step bootstrap of [`value_targets`]
/// (`(1 - beta) V(s', w_t) + beta max V(s', .)`), `g_t` the transition's
/// discount, `G_t = r_t` when the episode ended, and the rollout's last
/// transition bootstraps from `U_T` alone. `lambda = 0` is
/// [`value_targets`] (the paper's one-step target, bit for bit);
/// `lambda = 1` is the rollout's discounted return plus the discounted
/// bootstrap at its end. A larger lambda puts the weight on rewards the
/// rollout actually received and less on `max V` at the next state, so an
/// option whose value is overestimated (a short look-around that
/// bootstraps from nearly the state it left, through a max that includes
/// itself) is pulled down by what followed it.
///
/// # Panics
/// As [`value_targets`], or `lambda` outside `[0, 1]`.
pub fn lambda_targets(
    values: &[[f32; 2]],
    betas: &[[f32; 2]],
    rollout: &[Transition],
    gamma: f32,
    lambda: f32,
    allowed: [bool; 2],
) -> Vec<f32> {
    assert!((0.0..=1.0).contains(&lambda), "lambda must be in [0, 1]");
    if lambda == 0.0 {
        return value_targets(values, betas, rollout, gamma, allowed);
    }
    check_lengths(values, betas, rollout);
    let mut out = vec![0.0f32; rollout.len()];
    for (t, tr) in rollout.iter().enumerate().rev() {
        if tr.done {
            out[t] = tr.reward;
            continue;
        }
        let (vw, vmax, beta) = next(values, betas, tr, t, allowed);
        let u = (1.0 - beta) * vw + beta * vmax;
        let cont = match out.get(t + 1) {
            Some(&g_next) => (1.0 - lambda) * u + lambda * g_next,
            None => u,
        };
        out[t] = tr.reward + tr.discount(gamma) * cont;
    }
    out
}

/// Advantages of the intra-option policies: the paper's one-step
/// `delta_t = r_t + gamma V(s_{t+1}, w_t) - V(s_t, w_t)` (no bootstrap
/// after `done`), accumulated as GAE, `A_t = delta_t + gamma tau A_{t+1}`,
/// cut at episode ends and where the option changes (the next macro-step
/// belongs to another intra-option policy). `tau = 0` is the paper's form.
///
/// # Panics
/// As [`value_targets`].
pub fn advantages(
    values: &[[f32; 2]],
    betas: &[[f32; 2]],
    rollout: &[Transition],
    gamma: f32,
    tau: f32,
) -> Vec<f32> {
    check_lengths(values, betas, rollout);
    let mut out = vec![0.0f32; rollout.len()];
    let mut carry = 0.0f32;
    for (t, tr) in rollout.iter().enumerate().rev() {
        let vw = values[t + 1][tr.option];
        let g = tr.discount(gamma);
        let boot = if tr.done { 0.0 } else { g * vw };
        let delta = tr.reward + boot - values[t][tr.option];
        let chained = !tr.done && rollout.get(t + 1).is_some_and(|n| n.option == tr.option);
        carry = delta + if chained { g * tau * carry } else { 0.0 };
        out[t] = carry;
    }
    out
}

/// Targets and advantages of a policy without options (the atomic
/// method): `U_t = r_t + gamma V(s_{t+1})` (`r_t` when the episode ended)
/// and GAE, `A_t = delta_t + gamma tau A_{t+1}` with
/// `delta_t = U_t - V(s_t)`, cut at episode ends. `values` has one entry
/// per state (`T + 1`), `steps` a `(reward, done)` per transition. The
/// same numbers as [`value_targets`] and [`advantages`] with one option
/// that never terminates.
///
/// # Panics
/// `values` not of length `steps.len() + 1`.
pub fn gae(values: &[f32], steps: &[(f32, bool)], gamma: f32, tau: f32) -> (Vec<f32>, Vec<f32>) {
    assert_eq!(
        values.len(),
        steps.len() + 1,
        "values: one per state, T + 1"
    );
    let targets = steps
        .iter()
        .enumerate()
        .map(|(t, &(r, done))| if done { r } else { r + gamma * values[t + 1] })
        .collect();
    let mut advs = vec![0.0f32; steps.len()];
    let mut carry = 0.0f32;
    for (t, &(r, done)) in steps.iter().enumerate().rev() {
        let boot = if done { 0.0 } else { gamma * values[t + 1] };
        let delta = r + boot - values[t];
        let chained = !done && t + 1 < steps.len();
        carry = delta + if chained { gamma * tau * carry } else { 0.0 };
        advs[t] = carry;
    }
    (targets, advs)
}

/// Normalises advantages over a whole rollout (all environments):
/// subtracts their mean and divides by their standard deviation, or by
/// `min_sd` where that is larger (and never by less than `1e-8`). A floor
/// keeps a rollout without reward from scaling its critic's noise up to
/// unit-size advantages; `0` is plain normalisation. Returns the
/// deviation before the floor, so a run can log whether it binds.
pub fn normalise_advantages(advs: &mut [Vec<f32>], min_sd: f32) -> f32 {
    let n = advs.iter().map(Vec::len).sum::<usize>().max(1) as f32;
    let mean = advs.iter().flatten().sum::<f32>() / n;
    let var = advs
        .iter()
        .flatten()
        .map(|a| (a - mean) * (a - mean))
        .sum::<f32>()
        / n;
    let raw = var.sqrt();
    let sd = raw.max(min_sd).max(1e-8);
    for a in advs.iter_mut().flatten() {
        *a = (*a - mean) / sd;
    }
    raw
}

/// PPO's clipped surrogate, as a loss to minimise:
/// `-mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A))` with
/// `rho = exp(logp - logp_old)`. `logp` is `[B]`, on the tape.
///
/// # Errors
/// `logp` not of length `logp_old.len() == adv.len()`.
pub fn ppo_clip_loss(
    g: &mut Graph<'_>,
    logp: Var,
    logp_old: &[f32],
    adv: &[f32],
    eps: f32,
) -> Result<Var, NnError> {
    let b = logp_old.len();
    if adv.len() != b || g.shape(logp) != [b] {
        return Err(NnError::shape(
            "ppo_clip_loss",
            "log-probabilities, old log-probabilities and advantages differ in length",
            g.shape(logp),
            &[b, adv.len()],
        ));
    }
    let old = g.input(Tensor::new(&[b], logp_old.to_vec())?);
    let a = g.input(Tensor::new(&[b], adv.to_vec())?);
    let d = g.sub(logp, old)?;
    let rho = g.exp(d);
    let s1 = g.mul(rho, a)?;
    let clipped = g.clamp(rho, 1.0 - eps, 1.0 + eps);
    let s2 = g.mul(clipped, a)?;
    let m = g.minimum(s1, s2)?;
    let mean = g.mean(m);
    Ok(g.scale(mean, -1.0))
}

/// Coefficients of the termination loss, per transition and option:
/// `V(s_{t+1}, w) - max V(s_{t+1}, .) + xi` for every option `allowed`
/// permits (the paper sums the termination gradient over both options),
/// 0 for the others and for transitions that ended the episode. Row-major
/// `[T, 2]`.
///
/// # Panics
/// `values` not of length `rollout.len() + 1`.
pub fn termination_coefs(
    values: &[[f32; 2]],
    rollout: &[Transition],
    xi: f32,
    allowed: [bool; 2],
) -> Vec<f32> {
    assert_eq!(
        values.len(),
        rollout.len() + 1,
        "values: one per state, T + 1"
    );
    let mut out = Vec::with_capacity(2 * rollout.len());
    for (t, tr) in rollout.iter().enumerate() {
        let v = values[t + 1];
        let best = max_allowed(v, allowed);
        for w in 0..2 {
            out.push(if tr.done || !allowed[w] {
                0.0
            } else {
                v[w] - best + xi
            });
        }
    }
    out
}

/// The termination loss, `sum_t sum_w beta(s_{t+1}, w) coef_{t,w} / T` with
/// the coefficients of [`termination_coefs`] (constants, no gradient).
/// `beta_next` is `[2 T]` on the tape, both options' terminations at the
/// state *after* each macro-action, row-major like the coefficients.
/// Minimising it raises beta where an option is worse than the best by more
/// than the margin `xi`.
///
/// # Errors
/// `beta_next` not `[coefs.len()]`, or an odd length.
pub fn termination_loss(g: &mut Graph<'_>, beta_next: Var, coefs: &[f32]) -> Result<Var, NnError> {
    let b = coefs.len();
    if g.shape(beta_next) != [b] || !b.is_multiple_of(2) {
        return Err(NnError::shape(
            "termination_loss",
            "beta_next must be [2 x transitions]",
            g.shape(beta_next),
            &[b],
        ));
    }
    let c = g.input(Tensor::new(&[b], coefs.to_vec())?);
    let m = g.mul(beta_next, c)?;
    let s = g.sum(m);
    Ok(g.scale(s, 2.0 / b.max(2) as f32))
}

/// The option-value regression loss, `mean((V(s_t, w_t) - U_t)^2)`; `v`
/// is `[B]` on the tape (the value of the option taken).
///
/// # Errors
/// Different lengths.
pub fn value_loss(g: &mut Graph<'_>, v: Var, targets: &[f32]) -> Result<Var, NnError> {
    let u = g.input(Tensor::new(&[targets.len()], targets.to_vec())?);
    g.mse(v, u)
}

/// Log-density of `a = tanh(u)` under the squashed Gaussian with `mean`
/// and `log_std` (`[B, D]`), given the pre-squash sample `u` (`[B, D]`):
/// `sum_d (log N(u; mean, std) - ln(1 - tanh(u)^2 + 1e-6))`, `[B]`. The
/// correction does not depend on the parameters, so PPO ratios are those
/// of the Gaussian; it is kept so that the value is the true density.
///
/// # Errors
/// Different shapes.
pub fn squashed_log_prob(
    g: &mut Graph<'_>,
    mean: Var,
    log_std: Var,
    u: &Tensor,
) -> Result<Var, NnError> {
    let uv = g.input(u.clone());
    let lp = g.gaussian_log_prob(mean, log_std, uv)?;
    let s = g.sum_last(lp)?;
    let d = *u.shape().last().unwrap_or(&1);
    let corr: Vec<f32> = u
        .data()
        .chunks(d.max(1))
        .map(|row| {
            row.iter()
                .map(|&x| (1.0 - x.tanh().powi(2) + 1e-6).ln())
                .sum()
        })
        .collect();
    let c = g.input(Tensor::new(&[corr.len()], corr)?);
    g.sub(s, c)
}

/// [`squashed_log_prob`] of one sample outside a graph (rollouts): `mean`,
/// `log_std` and `u` of the same length.
pub fn squashed_log_prob_of(mean: &[f32], log_std: &[f32], u: &[f32]) -> f32 {
    let half_ln_tau = 0.5 * std::f32::consts::TAU.ln();
    mean.iter()
        .zip(log_std)
        .zip(u)
        .map(|((&m, &s), &x)| {
            let z = (x - m) * (-s).exp();
            -0.5 * z * z - s - half_ln_tau - (1.0 - x.tanh().powi(2) + 1e-6).ln()
        })
        .sum()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nn::{Grads, ParamStore, Workspace};

    fn tr(option: usize, reward: f32, done: bool) -> Transition {
        Transition {
            option,
            reward,
            done,
            duration: 1.0,
        }
    }

    fn close(a: f32, b: f32) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }

    #[test]
    fn lambda_targets_at_zero_are_the_one_step_targets_bit_for_bit() {
        let values = [[0.3, 0.7], [0.2, 0.9], [0.4, 0.1], [0.6, 0.5]];
        let betas = [[0.1, 0.2], [0.3, 0.6], [0.8, 0.05], [0.5, 0.5]];
        let rollout = [tr(1, 0.01, false), tr(0, 0.02, false), tr(0, 0.03, false)];
        for allowed in [[true, true], [true, false]] {
            let one = value_targets(&values, &betas, &rollout, 0.97, allowed);
            let lam = lambda_targets(&values, &betas, &rollout, 0.97, 0.0, allowed);
            assert_eq!(one, lam);
        }
    }

    #[test]
    fn lambda_targets_mix_the_received_return_with_the_bootstrap() {
        // s0 -(look, r 0.0)-> s1 -(look, r 0.0)-> s2 -(nav, r 0.5)-> s3.
        let values = [[0.2, 0.9], [0.1, 0.8], [0.6, 0.7], [0.4, 0.3]];
        let betas = [[0.0, 0.0], [0.5, 0.0], [0.0, 1.0], [0.25, 0.5]];
        let rollout = [tr(1, 0.0, false), tr(1, 0.0, false), tr(0, 0.5, false)];
        let (g, l) = (0.9f32, 0.5f32);
        let t = lambda_targets(&values, &betas, &rollout, g, l, [true, true]);
        // Last: one-step, U_3 = 0.75 * 0.4 + 0.25 * 0.4.
        let g2 = 0.5 + g * 0.4;
        // U_2 for option look: beta(s2, look) = 1, max V(s2) = 0.7.
        let g1 = 0.0 + g * ((1.0 - l) * 0.7 + l * g2);
        // U_1 for option look: beta(s1, look) = 0, V(s1, look) = 0.8.
        let g0 = 0.0 + g * ((1.0 - l) * 0.8 + l * g1);
        close(t[2], g2);
        close(t[1], g1);
        close(t[0], g0);
        // lambda = 1: the discounted return plus the discounted bootstrap.
        let mc = lambda_targets(&values, &betas, &rollout, g, 1.0, [true, true]);
        close(mc[0], g * g * (0.5 + g * 0.4));
        // The look self-loop's overestimate (V(s1, look) = 0.8) weighs
        // less in the target once lambda is above 0.
        let one = value_targets(&values, &betas, &rollout, g, [true, true]);
        assert!(
            t[0] < one[0] && mc[0] < one[0],
            "{} {} {}",
            one[0],
            t[0],
            mc[0]
        );
    }

    #[test]
    fn lambda_targets_do_not_cross_an_episode_end() {
        let values = [[0.2, 0.9], [0.1, 0.8], [5.0, 5.0], [0.4, 0.3]];
        let betas = [[0.0; 2]; 4];
        let rollout = [tr(0, 0.1, false), tr(0, 0.2, true), tr(0, 0.3, false)];
        let t = lambda_targets(&values, &betas, &rollout, 0.9, 0.8, [true, true]);
        close(t[1], 0.2);
        close(t[0], 0.1 + 0.9 * (0.2 * 0.1 + 0.8 * 0.2));
        close(t[2], 0.3 + 0.9 * 0.4);
    }

    #[test]
    fn value_target_uses_beta_and_values_of_the_next_state_for_the_option_taken() {
        // s0 -(option 0, r 0.1)-> s1 -(option 1, r 0.2, done)-> s2 (new episode).
        let values = [[1.5, 9.0], [2.0, 4.0], [100.0, 100.0]];
        let betas = [[0.9, 0.9], [0.25, 0.7], [0.5, 0.5]];
        let rollout = [tr(0, 0.1, false), tr(1, 0.2, true)];
        let u = value_targets(&values, &betas, &rollout, 0.99, [true, true]);
        // 0.1 + 0.99 * ((1 - 0.25) * 2 + 0.25 * 4): beta(s1, option 0) = 0.25.
        close(u[0], 0.1 + 0.99 * (0.75 * 2.0 + 0.25 * 4.0));
        close(u[0], 2.575);
        // Episode end: no bootstrap from the next episode's state.
        close(u[1], 0.2);
    }

    /// With look-around disabled, its (untrained) value never enters a
    /// target or a termination coefficient, however large it is.
    #[test]
    fn targets_and_terminations_take_the_max_over_the_allowed_options_only() {
        let values = [[1.5, 9.0], [2.0, 40.0], [3.0, 50.0]];
        let betas = [[0.5, 0.5]; 3];
        let rollout = [tr(0, 0.1, false), tr(0, 0.2, false)];
        let nav = [true, false];
        let u = value_targets(&values, &betas, &rollout, 0.99, nav);
        // max over navigation alone is V(s', nav) itself.
        close(u[0], 0.1 + 0.99 * 2.0);
        close(u[1], 0.2 + 0.99 * 3.0);
        let both = value_targets(&values, &betas, &rollout, 0.99, [true, true]);
        close(both[0], 0.1 + 0.99 * (0.5 * 2.0 + 0.5 * 40.0));
        let c = termination_coefs(&values, &rollout, 0.01, nav);
        // Navigation is the best allowed option: only the margin; the
        // disallowed option gets nothing.
        assert_eq!(c, vec![0.01, 0.0, 0.01, 0.0]);
        assert_eq!(max_allowed([1.0, 5.0], [false, true]), 5.0);
    }

    #[test]
    fn one_step_advantage_and_gae() {
        let values = [[1.5, 0.0], [2.0, 3.0], [1.0, 0.5], [7.0, 7.0]];
        let betas = [[0.0; 2]; 4];
        let rollout = [tr(0, 0.1, false), tr(0, 0.3, false), tr(0, 0.2, true)];
        let a = advantages(&values, &betas, &rollout, 0.99, 0.0);
        close(a[0], 0.1 + 0.99 * 2.0 - 1.5); // 0.58
        close(a[1], 0.3 + 0.99 * 1.0 - 2.0); // -0.71
        close(a[2], 0.2 - 1.0); // done: -0.8
        let g = advantages(&values, &betas, &rollout, 0.99, 0.95);
        let k = 0.99 * 0.95;
        close(g[2], -0.8);
        close(g[1], -0.71 + k * -0.8);
        close(g[0], 0.58 + k * (-0.71 + k * -0.8));
        // A change of option cuts the chain.
        let switched = [tr(0, 0.1, false), tr(1, 0.3, false), tr(1, 0.2, true)];
        let s = advantages(&values, &betas, &switched, 0.99, 0.95);
        close(s[0], 0.1 + 0.99 * 2.0 - 1.5);
        close(s[1], 0.3 + 0.99 * 0.5 - 3.0 + k * s[2]);
    }

    /// With time discounting a macro-step of k of 50 steps discounts by
    /// gamma^(k / 50): a 5-step navigation almost not at all, a full-length
    /// one by gamma, a 0-step one not at all; GAE's chain carries the same
    /// factor.
    #[test]
    fn time_discount_raises_gamma_to_the_share_of_the_step_cap() {
        use crate::oc::Discount;
        assert_eq!(Discount::Decision.duration(5, 50), 1.0);
        assert_eq!(Discount::Time.duration(5, 50), 0.1);
        assert_eq!(Discount::Time.duration(50, 50), 1.0);
        let timed = |option, reward, steps| Transition {
            duration: Discount::Time.duration(steps, 50),
            ..tr(option, reward, false)
        };
        let values = [[1.0, 0.5], [2.0, 3.0], [4.0, 1.0], [8.0, 8.0]];
        let betas = [[0.0; 2]; 4];
        let rollout = [timed(0, 0.1, 5), timed(0, 0.2, 50), timed(0, 0.3, 0)];
        let gamma = 0.5f32;
        let u = value_targets(&values, &betas, &rollout, gamma, [true, true]);
        close(u[0], 0.1 + 0.5f32.powf(0.1) * 2.0);
        close(u[1], 0.2 + 0.5 * 4.0);
        close(u[2], 0.3 + 8.0);
        let a = advantages(&values, &betas, &rollout, gamma, 1.0);
        let d = [u[0] - 1.0, u[1] - 2.0, u[2] - 4.0];
        close(a[2], d[2]);
        close(a[1], d[1] + 0.5 * d[2]);
        close(a[0], d[0] + 0.5f32.powf(0.1) * (d[1] + 0.5 * d[2]));
    }

    /// Loss value and its gradient with respect to the `[B]` input.
    fn with_grad(x: &[f32], f: impl Fn(&mut Graph<'_>, Var) -> Var) -> (f32, Vec<f32>) {
        let store = ParamStore::new();
        let mut g = Graph::new(&store, Workspace::new());
        let v = g.leaf(Tensor::new(&[x.len()], x.to_vec()).unwrap());
        let l = f(&mut g, v);
        let val = g.value(l).data()[0];
        let mut grads = Grads::new();
        g.backward(l, &mut grads).unwrap();
        (val, g.leaf_grad(v).unwrap().data().to_vec())
    }

    #[test]
    fn ppo_clip_sign_and_clipping() {
        let old = [0.0f32, 0.0, 0.0, 0.0];
        let r = 1.5f32.ln();
        // ratio 1.5 with A = +2: clipped at 1.2 (no gradient); with A = -2:
        // the unclipped -3 is the minimum (gradient flows); ratio 1 with
        // A = 1: plain; ratio 0.5 with A = +1: unclipped 0.5 is the minimum.
        let logp = [r, r, 0.0, 0.5f32.ln()];
        let adv = [2.0, -2.0, 1.0, 1.0];
        let (l, gr) = with_grad(&logp, |g, v| ppo_clip_loss(g, v, &old, &adv, 0.2).unwrap());
        close(l, -(2.4 - 3.0 + 1.0 + 0.5) / 4.0);
        // d/dlogp of -mean(rho A) = -rho A / B where unclipped.
        close(gr[0], 0.0);
        close(gr[1], 1.5 * 2.0 / 4.0);
        close(gr[2], -1.0 / 4.0);
        close(gr[3], -0.5 / 4.0);
    }

    /// Both options' terminations get the paper's gradient, each with its
    /// own coefficient, whichever option was taken.
    #[test]
    fn termination_pushes_beta_up_where_the_option_is_worse_and_ignores_episode_ends() {
        let values = [[0.0, 0.0], [1.0, 3.0], [5.0, 2.0], [1.0, 9.0]];
        let rollout = [tr(0, 0.0, false), tr(1, 0.0, false), tr(0, 0.0, true)];
        let beta_next = [0.5f32; 6];
        let coefs = termination_coefs(&values, &rollout, 0.01, [true, true]);
        // s1: navigation worth 1 vs best 3: -1.99; look-around is the best:
        // 0.01. s2: navigation best: 0.01; look-around 2 - 5 + 0.01 = -2.99
        // (taken or not). s3 belongs to the next episode.
        let want = [-1.99, 0.01, 0.01, -2.99, 0.0, 0.0];
        for (c, w) in coefs.iter().zip(want) {
            close(*c, w);
        }
        let (l, gr) = with_grad(&beta_next, |g, v| termination_loss(g, v, &coefs).unwrap());
        // Summed over the options, averaged over the 3 transitions.
        close(l, 0.5 * want.iter().sum::<f32>() / 3.0);
        for (g, w) in gr.iter().zip(want) {
            close(*g, w / 3.0); // negative: descent raises beta
        }
        // The option not taken at s2 (look-around) is pushed to terminate.
        assert!(gr[3] < 0.0);
    }

    #[test]
    fn value_loss_is_the_mean_squared_error() {
        let (l, gr) = with_grad(&[1.0, 2.0], |g, v| value_loss(g, v, &[0.5, 3.0]).unwrap());
        close(l, (0.25 + 1.0) / 2.0);
        close(gr[0], 2.0 * 0.5 / 2.0);
        close(gr[1], -2.0 / 2.0); // 2 (v - u) / B with v - u = -1
    }

    #[test]
    fn squashed_log_prob_matches_the_change_of_variables() {
        let store = ParamStore::new();
        let mut g = Graph::no_grad(&store, Workspace::new());
        let mean = g.input(Tensor::new(&[1, 2], vec![0.1, -0.2]).unwrap());
        let ls = g.input(Tensor::new(&[1, 2], vec![-0.5, 0.3]).unwrap());
        let u = Tensor::new(&[1, 2], vec![0.4, -1.0]).unwrap();
        let lp = squashed_log_prob(&mut g, mean, ls, &u).unwrap();
        let mut want = 0.0f64;
        for (((&m, &s), &x), _) in [0.1f64, -0.2]
            .iter()
            .zip(&[-0.5f64, 0.3])
            .zip(&[0.4f64, -1.0])
            .zip(0..2)
        {
            let sd = s.exp();
            let z = (x - m) / sd;
            want += -0.5 * z * z - s - 0.5 * std::f64::consts::TAU.ln();
            want -= (1.0 - x.tanh().powi(2) + 1e-6).ln();
        }
        close(g.value(lp).data()[0], want as f32);
        close(
            squashed_log_prob_of(&[0.1, -0.2], &[-0.5, 0.3], &[0.4, -1.0]),
            want as f32,
        );
    }

    #[test]
    fn advantages_are_normalised_over_the_rollout_with_a_floor_on_the_deviation() {
        // Two environments, [1, 2] and [3]: mean 2, deviation sqrt(2/3).
        let mut a = vec![vec![1.0, 2.0], vec![3.0]];
        close(normalise_advantages(&mut a, 0.0), (2.0f32 / 3.0).sqrt());
        let k = 1.0 / (2.0f32 / 3.0).sqrt();
        close(a[0][0], -k);
        close(a[0][1], 0.0);
        close(a[1][0], k);
        // A floor above the deviation divides by the floor instead.
        let mut a = vec![vec![1.0, 2.0], vec![3.0]];
        // The deviation returned is the one before the floor.
        close(normalise_advantages(&mut a, 10.0), (2.0f32 / 3.0).sqrt());
        close(a[0][0], -0.1);
        close(a[1][0], 0.1);
        // Equal advantages: all zero, not NaN.
        let mut a = vec![vec![0.5; 3]];
        assert_eq!(normalise_advantages(&mut a, 0.0), 0.0);
        assert!(a[0].iter().all(|&x| x == 0.0));
    }

    /// The one-option form on hand-computed numbers, and equal bit for bit
    /// to the option-critic's with one option that never terminates.
    #[test]
    fn gae_is_the_one_option_case() {
        let (g, tau) = (0.5, 0.5);
        let values = [1.0, 2.0, 4.0, 8.0];
        let steps = [(1.0, false), (0.5, true), (0.25, false)];
        let (u, a) = gae(&values, &steps, g, tau);
        // U: 1 + 0.5 * 2, 0.5 (ended), 0.25 + 0.5 * 8.
        assert_eq!(u, vec![2.0, 0.5, 4.25]);
        // delta: 2 - 1, 0.5 - 2, 4.25 - 4; chained only from t = 0 to 1.
        assert_eq!(a, vec![1.0 + 0.25 * -1.5, -1.5, 0.25]);
        let mut rng = nn::Rng::new(9);
        let values: Vec<f32> = (0..21).map(|_| rng.normal()).collect();
        let steps: Vec<(f32, bool)> = (0..20)
            .map(|_| (rng.uniform(), rng.uniform() < 0.2))
            .collect();
        let two: Vec<[f32; 2]> = values.iter().map(|&v| [v; 2]).collect();
        let betas = vec![[0.0; 2]; two.len()];
        let trs: Vec<Transition> = steps.iter().map(|&(r, d)| tr(0, r, d)).collect();
        let (u, a) = gae(&values, &steps, 0.99, 0.95);
        assert_eq!(u, value_targets(&two, &betas, &trs, 0.99, [true, false]));
        assert_eq!(a, advantages(&two, &betas, &trs, 0.99, 0.95));
    }
}
