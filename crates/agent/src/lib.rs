//! The agent side: the exploration environment over the simulator, the map
//! and the planner ([`env`]); the macro-actions, navigate to a goal and look
//! around ([`macros`]); the classic frontier agent ([`frontier`]); whole
//! episodes with their records ([`episode`]); the learned option-critic
//! and its baselines ([`oc`]); the evaluation protocol ([`protocol`]); and
//! a physics-free fake environment for tests ([`fake`]).

pub mod env;
pub mod episode;
pub mod fake;
pub mod frontier;
pub mod macros;
pub mod oc;
pub mod protocol;

pub use env::{
    Env, EnvConfig, EnvError, EnvTimings, Episode, ExploreEnv, Obs, Reward, SensorConfig, StepInfo,
    StepResult,
};
pub use episode::{
    run_frontier, run_frontier_with, EpisodeInfo, EpisodeRecord, FinalMap, FrontierAgent,
    FrontierConfig, FrontierDecision, MacroRecord, Recorder,
};
pub use frontier::{ChooserConfig, FrontierChooser, FrontierGoal};
pub use macros::{MacroAction, MacroConfig, MacroOutcome, MacroRunner, MacroStatus};
