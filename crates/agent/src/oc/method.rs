//! The methods of the paper's comparison: which options each may choose,
//! how its navigation goals are snapped, the macro-action settings it runs
//! with, and how it acts (through options, or one atomic action per step).

use nn::{NnError, ParamStore, Rng};
use serde::{Deserialize, Serialize};

use crate::macros::MacroConfig;
use crate::oc::net::{NetConfig, OptionCriticNet, ATOMIC_ACTIONS};

/// The atomic actions in the order of the atomic network's logits.
pub const ATOMIC: [sim::Action; ATOMIC_ACTIONS] = [
    sim::Action::MoveForward,
    sim::Action::TurnLeft,
    sim::Action::TurnRight,
];

/// How a method acts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Acting {
    /// Options chosen by the policy over options ([`Method::allowed`]),
    /// carried out as macro-actions.
    Options,
    /// One atomic action ([`ATOMIC`]) per step.
    Atomic,
}

/// The learned methods of the paper's comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Both options.
    Full,
    /// Look-around disabled: navigation only.
    Disabled,
    /// ANS-style: a goal anywhere on the map (not snapped to a frontier),
    /// same planner, no look-around.
    Arbitrary,
    /// No options: PPO over the atomic actions (forward, left, right),
    /// one decision per step, same encoders.
    Atomic,
}

impl Method {
    /// Parses a command-line name.
    pub fn parse(s: &str) -> Option<Method> {
        match s {
            "full" => Some(Method::Full),
            "disabled" => Some(Method::Disabled),
            "arbitrary" => Some(Method::Arbitrary),
            "atomic" => Some(Method::Atomic),
            _ => None,
        }
    }

    /// Its command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Method::Full => "full",
            Method::Disabled => "disabled",
            Method::Arbitrary => "arbitrary",
            Method::Atomic => "atomic",
        }
    }

    /// Options the policy may choose (navigation only for the atomic
    /// method, which has no options: its single value plays navigation's).
    pub fn allowed(self) -> [bool; 2] {
        match self {
            Method::Full => [true, true],
            Method::Disabled | Method::Arbitrary | Method::Atomic => [true, false],
        }
    }

    /// The macro-action settings it runs with, from `base`: the
    /// arbitrary-goal baseline navigates to its goal until it arrives,
    /// stalls, finds it unreachable or uses the step cap, since its goals
    /// are not frontier cells and "the frontier near the goal was seen"
    /// would end nearly every one of its navigations after one step.
    pub fn macro_config(self, base: &MacroConfig) -> MacroConfig {
        MacroConfig {
            stop_when_explored: base.stop_when_explored && self != Method::Arbitrary,
            ..*base
        }
    }

    /// The goal snapping its runs default to: `reachable` for the
    /// arbitrary-goal baseline, whose goals sampled outside the house
    /// would otherwise end without a step (free to re-sample, and after
    /// about 350 training episodes nearly all of its decisions,
    /// `docs/results.md`); `cell` for the others. [`TrainConfig::default`]
    /// keeps `cell`, what checkpoints written before the key existed were
    /// trained with.
    pub fn default_snap(self) -> Snap {
        match self {
            Method::Arbitrary => Snap::Reachable,
            _ => Snap::Cell,
        }
    }

    /// How it acts.
    pub fn acting(self) -> Acting {
        match self {
            Method::Atomic => Acting::Atomic,
            _ => Acting::Options,
        }
    }

    /// Its network, seeded: the option heads, or the atomic actions' heads.
    ///
    /// # Errors
    /// A name already in `store`.
    pub fn build_net(
        self,
        store: &mut ParamStore,
        config: NetConfig,
        rng: &mut Rng,
    ) -> Result<OptionCriticNet, NnError> {
        match self.acting() {
            Acting::Options => OptionCriticNet::new(store, config, rng),
            Acting::Atomic => OptionCriticNet::new_atomic(store, config, rng),
        }
    }

    /// Every method, in the paper's order.
    pub const ALL: [Method; 4] = [
        Method::Full,
        Method::Disabled,
        Method::Arbitrary,
        Method::Atomic,
    ];

    /// The names of [`Method::ALL`], comma-separated (for messages).
    pub fn known() -> String {
        Method::ALL.map(Method::name).join(", ")
    }
}

/// Where a navigation's goal may lie.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Goals {
    /// On the frontier: the sampled point snapped to a frontier cell
    /// ([`Snap`]), the paper's "navigate to a frontier".
    #[default]
    Frontier,
    /// Anywhere: the sampled point itself (or, with [`Snap::Reachable`],
    /// the reachable cell nearest to it), driven to until arrival, as
    /// [`Method::Arbitrary`] always does. With it, [`Method::Full`] is the
    /// option-critic over `arbitrary`'s navigation.
    Anywhere,
}

/// How the navigation option turns its sampled point on the map into a
/// goal.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Snap {
    /// The frontier cell nearest to the point, whatever it is
    /// ([`snap_to_frontier`]), driven to itself. Many such cells cannot be
    /// reached (at the foot of walls, inside the grown obstacles) or are
    /// where the agent stands: those navigations end without a step and
    /// the policy chooses again, which in practice works as re-sampling
    /// until a near, reachable frontier comes up (the default: it covered
    /// more than `reachable` in every configuration measured,
    /// `docs/results.md`). For [`Method::Arbitrary`]: the sampled cell
    /// itself, reachable or not (outside a mapped house it is not, and the
    /// navigation ends without a step).
    Cell,
    /// The frontier cell nearest to the point among those the agent can
    /// reach, in frontier regions of at least 6 cells (the frontier
    /// agent's rules, [`crate::frontier::FrontierChooser::nearest_to`]); the agent drives to
    /// it, or to the reachable cell nearest to it, and a frontier it fails
    /// to reach, or already stands at, is blacklisted. For
    /// [`Method::Arbitrary`]: the sampled cell if the agent can reach it,
    /// else the reachable cell nearest to it
    /// ([`crate::frontier::FrontierChooser::reachable_nearest_to`]), as a
    /// planner through unknown space heads for a goal it cannot reach.
    Reachable,
}
