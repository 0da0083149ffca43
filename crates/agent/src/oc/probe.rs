//! Does the network tell states apart? Over a set of states: how much each
//! map and RGB feature varies across them against its typical size, how
//! much the option values vary, and how much they move when the frontier
//! layer is blanked.

use nn::{Graph, ParamStore, Workspace};

use crate::oc::error::TrainError;
use crate::oc::net::OptionCriticNet;
use crate::oc::policy::{batch_inputs, heads_of, rgb_features_of, StateIn};

/// Index of the frontier layer among the five map channels.
const FRONTIER: usize = 4;

/// Quartiles of a per-feature ratio.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quartiles {
    /// 25th percentile.
    pub q1: f64,
    /// Median.
    pub median: f64,
    /// 75th percentile.
    pub q3: f64,
}

fn quartiles(mut v: Vec<f64>) -> Quartiles {
    if v.is_empty() {
        return Quartiles {
            q1: f64::NAN,
            median: f64::NAN,
            q3: f64::NAN,
        };
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Quartiles {
        q1: at(0.25),
        median: at(0.5),
        q3: at(0.75),
    }
}

/// What [`probe`] measured.
#[derive(Clone, Debug, PartialEq)]
pub struct Probe {
    /// States probed.
    pub states: usize,
    /// Per map feature: its standard deviation across the states over its
    /// mean magnitude (features that are 0 on every state left out).
    pub map_spread: Quartiles,
    /// Map features that are 0 on every state.
    pub map_dead: usize,
    /// Map features in all.
    pub map_features: usize,
    /// The same for the RGB features (`None` without an RGB branch).
    pub rgb_spread: Option<Quartiles>,
    /// Per option (navigate, look around): the standard deviation of
    /// `V(s, w)` across the states.
    pub value_sd: [f64; 2],
    /// Per option: the mean of `|V(s, w)|`.
    pub value_mean_abs: [f64; 2],
    /// Per option: the mean of `|V(s, w) - V(s without its frontier, w)|`.
    pub frontier_blank_change: [f64; 2],
}

/// Standard deviation over mean magnitude of each column of `x` (`[n, k]`
/// row-major); returns the ratios of the columns that are not all 0, and
/// how many are.
fn spreads(x: &[f32], k: usize) -> (Vec<f64>, usize) {
    let n = x.len() / k.max(1);
    let (mut out, mut dead) = (Vec::new(), 0);
    for j in 0..k {
        let col: Vec<f64> = (0..n).map(|i| f64::from(x[i * k + j])).collect();
        let mag = col.iter().map(|v| v.abs()).sum::<f64>() / n.max(1) as f64;
        if mag == 0.0 {
            dead += 1;
            continue;
        }
        let mean = col.iter().sum::<f64>() / n as f64;
        let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        out.push(var.sqrt() / mag);
    }
    (out, dead)
}

/// A state as the network sees it ([`crate::oc::PolicyAgent::observe`]).
#[derive(Clone)]
pub struct Observed(pub(crate) StateIn);

/// Probes `net` on `states` (at least two).
///
/// # Errors
/// States that do not fit the network.
pub(crate) fn probe(
    net: &OptionCriticNet,
    store: &ParamStore,
    states: &[StateIn],
) -> Result<Probe, TrainError> {
    if states.len() < 2 {
        return Err(TrainError::Mismatch(
            "the probe needs two states at least".into(),
        ));
    }
    let mut ws = Workspace::new();
    let feats = rgb_features_of(net, store, &mut ws, states)?;
    let sr: Vec<&StateIn> = states.iter().collect();
    let fr: Vec<&Vec<f32>> = feats.iter().collect();
    let (maps, _) = batch_inputs(&net.config, &sr, &fr)?;
    let mut g = Graph::no_grad(store, std::mem::take(&mut ws));
    let mv = g.input(maps);
    let m = net.map_features(&mut g, mv)?;
    let k = g.shape(m)[1];
    let (map_ratios, map_dead) = spreads(g.value(m).data(), k);
    drop(g);
    let rgb_spread = net
        .config
        .rgb
        .then(|| quartiles(spreads(&feats.concat(), 512).0));
    let heads = heads_of(net, store, &mut ws, states, &feats)?;
    let blanked: Vec<StateIn> = states
        .iter()
        .map(|s| {
            let mut v = Vec::new();
            s.map.extend_into(&mut v);
            let plane = v.len() / 5;
            v[FRONTIER * plane..(FRONTIER + 1) * plane].fill(0.0);
            Ok(StateIn {
                map: crate::oc::policy::PackedMap::pack(&v)
                    .ok_or_else(|| TrainError::Mismatch("map not binary".into()))?,
                ..s.clone()
            })
        })
        .collect::<Result<_, TrainError>>()?;
    let heads_b = heads_of(net, store, &mut ws, &blanked, &feats)?;
    let n = states.len() as f64;
    let mut value_sd = [0.0; 2];
    let mut value_mean_abs = [0.0; 2];
    let mut frontier_blank_change = [0.0; 2];
    for w in 0..2 {
        let v: Vec<f64> = heads.iter().map(|h| f64::from(h.values[w])).collect();
        let mean = v.iter().sum::<f64>() / n;
        value_sd[w] = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        value_mean_abs[w] = v.iter().map(|x| x.abs()).sum::<f64>() / n;
        frontier_blank_change[w] = heads
            .iter()
            .zip(&heads_b)
            .map(|(a, b)| f64::from((a.values[w] - b.values[w]).abs()))
            .sum::<f64>()
            / n;
    }
    Ok(Probe {
        states: states.len(),
        map_spread: quartiles(map_ratios),
        map_dead,
        map_features: k,
        rgb_spread,
        value_sd,
        value_mean_abs,
        frontier_blank_change,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::oc::net::NetConfig;
    use nn::Rng;

    /// Quartiles and spreads on hand-computed numbers.
    #[test]
    fn spreads_and_quartiles_by_hand() {
        // Column 0: 1, 3 (sd 1, mean magnitude 2); column 1: all 0;
        // column 2: constant 5 (sd 0).
        let (r, dead) = spreads(&[1.0, 0.0, 5.0, 3.0, 0.0, 5.0], 3);
        assert_eq!(dead, 1);
        assert_eq!(r, vec![0.5, 0.0]);
        let q = quartiles(vec![4.0, 1.0, 3.0, 2.0, 5.0]);
        assert_eq!((q.q1, q.median, q.q3), (2.0, 3.0, 4.0));
    }

    /// On random maps a freshly initialised network's features and values
    /// vary across states, and blanking the frontier moves the values.
    #[test]
    fn a_network_that_reads_the_map_shows_spread() {
        let nc = NetConfig {
            map_channels: [8, 8, 16, 16, 16, 16, 16],
            map_hidden: 32,
            rgb: false,
            trunk: 32,
            ..NetConfig::default()
        };
        let mut store = ParamStore::new();
        let mut rng = Rng::new(3);
        let net = OptionCriticNet::new(&mut store, nc, &mut rng).unwrap();
        let states = crate::oc::policy::random_states(&mut rng, 6, 0);
        let p = probe(&net, &store, &states).unwrap();
        assert_eq!((p.states, p.map_features), (6, 32));
        assert!(p.map_spread.median > 0.0 && p.map_spread.median.is_finite());
        assert!(p.value_sd[0] > 0.0 && p.frontier_blank_change[0] > 0.0);
        assert!(p.rgb_spread.is_none());
        assert!(probe(&net, &store, &states[..1]).is_err());
    }
}
